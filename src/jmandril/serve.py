"""`jmandril serve RUN --data DIR`: a local page to draw a demonstration on.

Pick a meta-test task, draw a path on its training environment by clicking cells (or
take one of its sampled demos), and see what the run's prior does with that one demo:
the prior's reward map, the map after k SGD steps, the hard-optimal policy's path from
the demo's start, and the EVD before and after, on both of the task's environments
(the one drawn on, and the test environment: the same units elsewhere).

`DemoPage` is the whole logic, callable without a server; `serve` puts it behind the
standard library's threading HTTP server on 127.0.0.1 only. Every request is validated:
a bad one gets a 400 whose JSON says, in one line, what is wrong (a cell off the grid, a
step that is not a move, a path of the wrong length), never a 500. Requests must name
this machine as their Host (and Origin, where a browser sends one), and POST bodies must
be `application/json`: another site's page cannot make this one compute, and a DNS
rebinding cannot read it. A client that stalls is dropped after SOCKET_TIMEOUT seconds,
without holding up the others. Each request logs one line on stderr.
"""

from __future__ import annotations

import json
import re
import sys
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, HTTPServer, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlparse

import jax
import jax.numpy as jnp
import numpy as np

from jmandril import irl, maml, planning, train
from jmandril.envs.spriteworld import dataset, methods
from jmandril.envs.spriteworld import task as task_lib

MAX_STEPS = 50  # adaptation steps one request may ask for
MAX_BODY = 1 << 16  # bytes of a request body
SOCKET_TIMEOUT = 10.0  # seconds a client may take to send its request
LOCAL_HOSTS = ("127.0.0.1", "localhost")


class RequestError(ValueError):
    """A request the page cannot answer; its message says why, in one line."""


class DemoPage:
    """A trained SpriteWorld run and the meta-test tasks it adapts to.

    Args:
      run: a run directory of a gradient method (mandril or pretrain).
      data_dir: the SpriteWorld data set it was trained on.
      which: the checkpoint, "best" or "latest".
    """

    def __init__(self, run: str, data_dir: str, which: str = "best"):
        method, cfg, params = train.load_params(run, which)
        if cfg.env != methods.ENV or methods.is_conditional(method):
            raise ValueError(f"{run} is a {method} run of {cfg.env}; serve adapts the "
                             "SpriteWorld gradient methods (mandril, pretrain).")
        self.run, self.method, self.cfg, self.params = str(run), method, cfg, params
        self.splits = {s: dataset.load_split(data_dir, s) for s in methods.TEST_SPLITS}
        mdp = task_lib.spriteworld_mdp()
        self.mdp = mdp
        self._next = np.asarray(mdp.next_state)
        fn = methods.reward_fn(method, cfg)
        self._reward = jax.jit(fn)

        def step(params, image, states, lr):
            """One SGD step, and whether its gradient was finite (one device call)."""
            grads = jax.grad(maml.irl_loss)(params, mdp, fn, maml.demo_target(mdp, image, states))
            finite = jnp.all(jnp.stack([jnp.isfinite(g).all()
                                        for g in jax.tree_util.tree_leaves(grads)]))
            return jax.tree_util.tree_map(lambda p, g: p - lr * g, params, grads), finite

        self._step = jax.jit(step)

        def judge(reward, cost, init):
            env = mdp.replace(init=init)
            _, log_policy = planning.hard_value_iteration(env, reward)  # planned once
            return irl.expected_value_difference(env, -cost, log_policy), log_policy

        self._judge = jax.jit(judge)

    # ---- the requests ----------------------------------------------------------------

    def tasks(self) -> dict:
        """What the page needs first: the splits and their sizes, the grid, the run."""
        return {"splits": {s: int(d.num_tasks) for s, d in self.splits.items()},
                "grid": task_lib.GRID, "horizon": task_lib.HORIZON,
                "run": Path(self.run).name,  # not the machine's absolute path
                "method": self.method, "steps": self.cfg.inner_steps,
                "lr": self.cfg.inner_lr, "max_steps": MAX_STEPS}

    def task(self, split, index) -> dict:
        """One task: both environments' images [80, 80, 3], the prior's reward maps
        [20, 20] and the training environment's sampled demos as [row, col] paths."""
        data, i = self._task_index(split, index)
        rewards = [self._map(self._reward(self.params, data.image[i, e])) for e in (0, 1)]
        demos = [[self._cell(s) for s in d] for d in data.demo_states[i, 0]]
        return {"split": split, "index": i, "images": data.image[i].tolist(),
                "prior": rewards, "demos": demos}

    def adapt(self, split, index, path, steps=None, lr=None) -> dict:
        """Adapts the prior on one drawn demo, `path` [[row, col]] of T+1 cells, by
        `steps` SGD steps at `lr` (default: the run's inner steps and rate), and
        judges the prior and the adapted reward on both environments."""
        data, i = self._task_index(split, index)
        states = self.path_states(path)
        steps = self.cfg.inner_steps if steps is None else _int(steps, "steps", 0, MAX_STEPS)
        lr = self.cfg.inner_lr if lr is None else _rate(lr)
        params = self.params
        image = data.image[i, 0]
        demo = jnp.asarray(states[None])
        for k in range(steps):
            params, finite = self._step(params, image, demo, lr)
            if not bool(finite):
                raise RequestError(f"adaptation step {k + 1} is not finite at lr {lr:g}; "
                                   "lower the rate.")
        out = {"split": split, "index": i, "steps": steps, "lr": lr, "path": path,
               "adapted": [], "evd_prior": [], "evd_adapted": []}
        for e in (0, 1):
            cost, init = data.cost[i, e], data.init[i, e]
            prior = self._reward(self.params, data.image[i, e])
            reward = self._reward(params, data.image[i, e])
            if not bool(jnp.isfinite(reward).all()):  # finite parameters, overflowing reward
                raise RequestError(f"the adapted reward is not finite at lr {lr:g}; lower "
                                   "the rate.")
            evd0, _ = self._judge(prior, cost, init)
            evd, log_policy = self._judge(reward, cost, init)
            out["adapted"].append(self._map(reward))
            out["evd_prior"].append(float(evd0))
            out["evd_adapted"].append(float(evd))
            if e == 0:  # the hard policy's path from the demo's start
                out["policy_path"] = self._rollout(np.asarray(log_policy), int(states[0]))
        return out

    # ---- validation ------------------------------------------------------------------

    def path_states(self, path) -> np.ndarray:
        """Checks a drawn path [[row, col], ...] and returns its states [T+1]."""
        T, G = task_lib.HORIZON, task_lib.GRID
        if not isinstance(path, list) or not path:
            raise RequestError("path must be a list of [row, col] cells.")
        states = []
        for t, cell in enumerate(path):
            if (not isinstance(cell, list) or len(cell) != 2
                    or not all(isinstance(c, int) and not isinstance(c, bool) for c in cell)):
                raise RequestError(f"path step {t}: {cell!r} is not a [row, col] pair of ints.")
            row, col = cell
            if not (0 <= row < G and 0 <= col < G):
                raise RequestError(f"path step {t}: cell ({row}, {col}) is off the {G}x{G} "
                                   "grid.")
            states.append(row * G + col)
            if t and states[-1] not in self._next[states[-2]]:
                r0, c0 = path[t - 1]
                raise RequestError(f"path step {t}: ({r0}, {c0}) -> ({row}, {col}) is not a move "
                                   "(each step goes to one of the 8 neighbouring cells).")
        if len(states) != T + 1:
            raise RequestError(f"path must have T+1 = {T + 1} cells (a demo's); it has "
                               f"{len(states)}.")
        return np.asarray(states, np.int32)

    def _task_index(self, split, index):
        if not isinstance(split, str) or split not in self.splits:
            raise RequestError(f"unknown split {split!r}; choose one of "
                               f"{', '.join(self.splits)}.")
        data = self.splits[split]
        return data, _int(index, "index", 0, data.num_tasks - 1)

    # ---- helpers ---------------------------------------------------------------------

    @staticmethod
    def _cell(state) -> list[int]:
        return [int(state) // task_lib.GRID, int(state) % task_lib.GRID]

    @staticmethod
    def _map(reward) -> list:
        G = task_lib.GRID
        return np.round(np.asarray(reward, np.float64).reshape(G, G), 5).tolist()

    def _rollout(self, log_policy: np.ndarray, start: int) -> list[list[int]]:
        s, path = start, [self._cell(start)]
        for t in range(log_policy.shape[0]):
            s = int(self._next[s, int(np.argmax(log_policy[t, s]))])
            path.append(self._cell(s))
        return path


def _int(value, name: str, low: int, high: int) -> int:
    """A JSON int in [low, high] (a str, even "3", is not one)."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise RequestError(f"{name} must be an int in [{low}, {high}], got {value!r}.")
    out = value
    if not low <= out <= high:
        raise RequestError(f"{name} must be an int in [{low}, {high}], got {out}.")
    return out


def _query_int(query: dict, name: str):
    """A query string's field as an int where it is decimal text, else as given (then
    `_int` names it)."""
    text = query.get(name)
    if isinstance(text, str) and re.fullmatch(r"-?[0-9]+", text):
        return int(text)
    return text


def _rate(value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or \
            not 0 < value < float("inf"):
        raise RequestError(f"lr must be a finite number > 0, got {value!r}.")
    return float(value)


# ---- the server ----------------------------------------------------------------------


def make_handler(page: DemoPage):
    """The HTTP handler class of `page`: GET /, /api/tasks, /api/task; POST /api/adapt."""

    class Handler(BaseHTTPRequestHandler):
        server_version = "jmandril-serve"
        timeout = SOCKET_TIMEOUT  # StreamRequestHandler: the socket's own timeout

        def log_message(self, fmt, *args):  # one line per request, on stderr
            sys.stderr.write(f"{self.address_string()} {fmt % args}\n")

        def log_error(self, fmt, *args):  # a malformed or stalled request: one line too
            self.log_message(fmt, *args)

        def _send(self, status: int, body: bytes, kind: str) -> None:
            try:
                self.send_response(status)
                self.send_header("Content-Type", kind)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                self.wfile.write(body)
            except (BrokenPipeError, ConnectionResetError, TimeoutError):
                self.close_connection = True  # the client left: nothing to tell it

        def _json(self, status: int, obj) -> None:
            self._send(status, json.dumps(obj, allow_nan=False).encode(), "application/json")

        def _answer(self, fn) -> None:
            try:
                self._json(HTTPStatus.OK, fn())
            except RequestError as err:
                self._json(HTTPStatus.BAD_REQUEST, {"error": str(err)})
            except Exception as err:  # noqa: BLE001  a bug still answers in one line
                # Every bad request is a RequestError (tests/test_serve.py's corpus): what
                # else is raised is this program's fault, said as such, never a 400.
                sys.stderr.write(f"internal error on {self.path}: {type(err).__name__}: "
                                 f"{err}\n")
                self._json(HTTPStatus.INTERNAL_SERVER_ERROR,
                           {"error": f"internal error: {type(err).__name__}: {err}"[:300]})

        def _local(self) -> bool:
            """Host (and Origin, if sent) name this machine; else a 403, answered here."""
            port = self.server.server_address[1]
            allowed = {f"{h}:{port}" for h in LOCAL_HOSTS}
            host = self.headers.get("Host", "")
            origin = self.headers.get("Origin")
            if host not in allowed:
                why = f"Host {host!r} is not this machine (127.0.0.1:{port})."
            elif origin is not None and origin not in {f"http://{a}" for a in allowed}:
                why = f"Origin {origin!r} is not this page's."
            else:
                return True
            self._json(HTTPStatus.FORBIDDEN, {"error": why[:300]})
            return False

        def do_GET(self):  # noqa: N802  (http.server's name)
            if not self._local():
                return
            url = urlparse(self.path)
            query = {k: v[0] for k, v in parse_qs(url.query).items()}
            if url.path in ("/", "/index.html"):
                self._send(HTTPStatus.OK, PAGE.encode(), "text/html; charset=utf-8")
            elif url.path == "/api/tasks":
                self._answer(page.tasks)
            elif url.path == "/api/task":
                self._answer(lambda: page.task(query.get("split"), _query_int(query, "index")))
            else:
                self._json(HTTPStatus.NOT_FOUND, {"error": f"no such page: {url.path}"})

        def do_POST(self):  # noqa: N802
            if not self._local():
                return
            kind = self.headers.get("Content-Type", "").split(";")[0].strip().lower()
            if kind != "application/json":
                self._json(HTTPStatus.UNSUPPORTED_MEDIA_TYPE,
                           {"error": f"POST bodies must be application/json, got {kind!r}."})
                return
            if urlparse(self.path).path != "/api/adapt":
                self._json(HTTPStatus.NOT_FOUND, {"error": f"no such page: {self.path}"})
                return
            self._answer(self._adapt)

        def _adapt(self):
            try:
                length = int(self.headers.get("Content-Length", "0"))
            except ValueError:
                raise RequestError("Content-Length is not a number.") from None
            if not 0 < length <= MAX_BODY:
                raise RequestError(f"the request body must be 1 to {MAX_BODY} bytes of JSON.")
            try:
                body = json.loads(self.rfile.read(length))
            except (ValueError, UnicodeDecodeError):
                raise RequestError("the request body is not JSON.") from None
            except RecursionError:
                raise RequestError("the request body is nested too deeply.") from None
            if not isinstance(body, dict):
                raise RequestError("the request body must be a JSON object.")
            unknown = sorted(set(body) - {"split", "index", "path", "steps", "lr"})
            if unknown:
                raise RequestError(f"unknown fields {unknown}; send split, index, path, "
                                   "steps, lr.")
            return page.adapt(body.get("split"), body.get("index"), body.get("path"),
                              body.get("steps"), body.get("lr"))

    return Handler


class _Server(ThreadingHTTPServer):
    daemon_threads = True  # a stalled client's thread does not keep the program alive

    def handle_error(self, request, client_address):
        # The handler answers every error it can; what is left (a client gone mid-read)
        # is one line, not socketserver's traceback.
        err = sys.exc_info()[1]
        sys.stderr.write(f"{client_address[0]} dropped: {type(err).__name__}: {err}\n")


def make_server(page: DemoPage, port: int = 8000) -> HTTPServer:
    """A threading HTTP server for `page` on 127.0.0.1:`port` (0: any free port)."""
    return _Server(("127.0.0.1", port), make_handler(page))


def serve(run: str, data_dir: str, *, port: int = 8000, which: str = "best") -> None:
    """Serves the page until interrupted (Ctrl-C)."""
    page = DemoPage(run, data_dir, which)
    page.adapt(methods.TEST_SPLITS[0], 0, page.task(methods.TEST_SPLITS[0], 0)["demos"][0])
    server = make_server(page, port)  # compiled above, so the first click is quick
    print(f"serving {run} at http://127.0.0.1:{server.server_port}/ (Ctrl-C to stop)",
          flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()


# The page: plain HTML and JavaScript, no assets to fetch (the machine may be offline).
PAGE = (Path(__file__).with_name("serve_page.html")).read_text()

__all__ = ["DemoPage", "RequestError", "make_handler", "make_server", "serve", "PAGE"]
