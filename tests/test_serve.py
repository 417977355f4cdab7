"""`jmandril serve`: the page's logic, its HTTP answers, and (slow tier) the page itself
driven in headless Chromium."""

import json
import shutil
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest

from jmandril import config, serve, train
from jmandril.envs.spriteworld import task as task_lib

SPLIT = "test_new_positions"


@pytest.fixture(scope="module")
def run(data_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("serve") / "run"
    cfg = config.from_dict(dict(batch_size=4, meta_steps=2, eval_every=2, checkpoint_every=2,
                                val_tasks=2, inner_lr=0.05, outer_lr=0.01,
                                spriteworld={"widths": [4, 4, 4, 4]}))
    train.train("mandril", cfg, data_dir=str(data_dir), out=str(out), progress=False)
    return out


@pytest.fixture(scope="module")
def page(run, data_dir):
    return serve.DemoPage(str(run), str(data_dir))


@pytest.fixture(scope="module")
def server(page):
    srv = serve.make_server(page, port=0)
    thread = threading.Thread(target=srv.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{srv.server_port}"
    srv.shutdown()
    srv.server_close()


def _request(url, body=None, raw=None):
    data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
    req = urllib.request.Request(url, data=data, headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=60) as res:
            return res.status, json.loads(res.read())
    except urllib.error.HTTPError as err:
        return err.code, json.loads(err.read())


def test_a_sampled_demo_adapts_the_prior_and_is_judged_on_both_environments(page):
    T = task_lib.HORIZON
    view = page.task(SPLIT, 1)
    assert np.shape(view["images"]) == (2, 80, 80, 3) and np.shape(view["prior"]) == (2, 20, 20)
    demo = view["demos"][0]
    assert len(demo) == T + 1
    out = page.adapt(SPLIT, 1, demo, steps=3, lr=0.5)
    assert np.shape(out["adapted"]) == (2, 20, 20)
    assert not np.allclose(out["adapted"][0], view["prior"][0])  # one demo moved the map
    assert len(out["policy_path"]) == T + 1 and out["policy_path"][0] == demo[0]
    for a, b in zip(out["policy_path"], out["policy_path"][1:], strict=False):  # legal moves
        assert max(abs(a[0] - b[0]), abs(a[1] - b[1])) <= 1
    assert all(np.isfinite(out["evd_prior"] + out["evd_adapted"]))
    # Zero steps leave the prior: its EVD is the prior's.
    still = page.adapt(SPLIT, 1, demo, steps=0)
    np.testing.assert_allclose(still["adapted"][0], view["prior"][0])
    assert still["evd_adapted"] == still["evd_prior"]


def test_bad_requests_get_a_400_that_says_what_is_wrong(server, page):
    demo = page.task(SPLIT, 0)["demos"][0]
    status, info = _request(server + "/api/tasks")
    assert status == 200 and info["splits"][SPLIT] == 4 and info["horizon"] == 15
    off = [list(c) for c in demo]
    off[3] = [off[3][0], 20]
    jump = [list(c) for c in demo]
    jump[5] = [(jump[4][0] + 3) % 20, jump[4][1]]
    cases = {
        "step 3: cell (": {"split": SPLIT, "index": 0, "path": off},
        "step 5: (": {"split": SPLIT, "index": 0, "path": jump},
        "path must have T+1 = 16 cells (a demo's); it has 4": {"split": SPLIT, "index": 0,
                                                        "path": demo[:4]},
        "path step 0: 'x' is not a [row, col] pair": {"split": SPLIT, "index": 0,
                                                      "path": ["x"]},
        "unknown split 'nope'": {"split": "nope", "index": 0, "path": demo},
        "index must be an int in [0, 3], got 9": {"split": SPLIT, "index": 9, "path": demo},
        "index must be an int in [0, 3], got '3'": {"split": SPLIT, "index": "3", "path": demo},
        "steps must be an int in [0, 50]": {"split": SPLIT, "index": 0, "path": demo,
                                            "steps": 1000},
        "lr must be a finite number > 0": {"split": SPLIT, "index": 0, "path": demo,
                                           "lr": -1},
        "unknown fields ['evil']": {"split": SPLIT, "index": 0, "path": demo, "evil": 1},
    }
    for message, body in cases.items():
        status, out = _request(server + "/api/adapt", body)
        assert status == 400 and message in out["error"], (message, out)
        assert "\n" not in out["error"]
    assert "off the 20x20 grid" in _request(server + "/api/adapt", cases["step 3: cell ("])[1][
        "error"]
    assert "is not a move" in _request(server + "/api/adapt", cases["step 5: ("])[1]["error"]
    status, out = _request(server + "/api/adapt", raw=b"{not json")
    assert status == 400 and out["error"] == "the request body is not JSON."
    status, out = _request(server + f"/api/task?split={SPLIT}&index=-1")
    assert status == 400 and "index must be an int in [0, 3], got -1" in out["error"]
    for text in ("--3", "3.0", "%EF%BC%93"):  # not decimal text: named as given
        status, out = _request(server + f"/api/task?split={SPLIT}&index={text}")
        assert status == 400 and "index must be an int in [0, 3], got '" in out["error"], text
    status, out = _request(server + "/nowhere")
    assert status == 404
    status, out = _request(server + "/api/adapt", {"split": SPLIT, "index": 0, "path": demo})
    assert status == 200 and len(out["policy_path"]) == 16
    with urllib.request.urlopen(server + "/", timeout=30) as res:
        assert b"Draw a demonstration" in res.read()


def _raw(server, method, path, body=b"", headers=None):
    """One request with exactly these headers (http.client adds no Origin)."""
    import http.client
    from urllib.parse import urlparse

    url = urlparse(server)
    conn = http.client.HTTPConnection(url.hostname, url.port, timeout=60)
    conn.request(method, path, body=body or None, headers=headers or {})
    res = conn.getresponse()
    out = res.status, json.loads(res.read())  # strict: a NaN would not parse in a browser
    conn.close()
    return out


def test_the_server_answers_hostile_requests_without_a_500_and_keeps_serving(
        server, page, capsys):
    import socket
    from urllib.parse import urlparse

    demo = page.task(SPLIT, 0)["demos"][0]
    js = {"Content-Type": "application/json"}
    deep = b"[" * 20_000 + b"]" * 20_000
    for body, want in ((b'{"split": []}', "unknown split []"),
                       (b"{}", "unknown split None"),
                       (deep, "the request body is nested too deeply."),
                       (json.dumps({"split": SPLIT, "index": 0, "path": demo,
                                    "lr": 1e30}).encode(), "not finite")):
        status, out = _raw(server, "POST", "/api/adapt", body, js)
        assert status == 400 and want in out["error"], (body[:40], out)
    status, out = _raw(server, "POST", "/api/adapt", b'{"split": "x"}',
                       {"Content-Type": "text/plain"})
    assert status == 415 and "application/json" in out["error"]
    status, out = _raw(server, "GET", "/api/tasks", headers={"Host": "evil.example"})
    assert status == 403 and "Host 'evil.example' is not this machine" in out["error"]
    status, out = _raw(server, "POST", "/api/adapt", b"{}", {
        **js, "Origin": "http://evil.example"})
    assert status == 403 and "Origin 'http://evil.example'" in out["error"]
    status, out = _raw(server, "GET", "/api/tasks")
    assert status == 200 and "/" not in out["run"]  # no absolute path of this machine
    # A client that promises a body and never sends it holds up no one else.
    url = urlparse(server)
    stalled = socket.create_connection((url.hostname, url.port))
    stalled.sendall(b"POST /api/adapt HTTP/1.1\r\nHost: %s\r\nContent-Type: "
                    b"application/json\r\nContent-Length: 100\r\n\r\n" % url.netloc.encode())
    try:
        status, _ = _raw(server, "GET", f"/api/task?split={SPLIT}&index=0")
        assert status == 200
    finally:
        stalled.close()
    # One log line per request, on stderr; the stalled request's own (a 400 once its
    # client left) is waited for here, so that it lands in no other test's output.
    _raw(server, "GET", "/api/tasks")
    err = ""
    for _ in range(150):
        err += capsys.readouterr().err
        if '"POST /api/adapt HTTP/1.1" 400' in err.split('"GET /api/task?')[-1]:
            break
        time.sleep(0.1)
    lines = [line for line in err.splitlines() if "/api/tasks" in line]
    assert lines and '"GET /api/tasks HTTP/1.1" 200' in lines[-1]


def test_serve_refuses_what_it_cannot_show_in_one_line(run, data_dir, tmp_path, capsys):
    from jmandril import cli

    assert cli.main(["serve", str(tmp_path), "--data", str(data_dir)]) == 2
    # The module's server thread may log a request line meanwhile; the CLI's is one line.
    err = [line for line in capsys.readouterr().err.splitlines()
           if not line.startswith("127.0.0.1 ")]
    assert len(err) == 1 and "is not a jmandril run directory" in err[0]
    assert cli.main(["serve", str(run), "--data", str(tmp_path / "none")]) == 2
    assert "Traceback" not in capsys.readouterr().err


CHROMIUM = shutil.which("chromium")


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None or shutil.which("chromedriver") is None,
                    reason="needs Debian's chromium and chromium-driver (.ci/run installs them)")
def test_the_page_draws_a_demo_and_shows_the_adapted_map_in_headless_chromium(
        server, page, tmp_path):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--window-size=1100,900",
                 f"--user-data-dir={tmp_path / 'profile'}"):
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=options)
    try:
        driver.get(server + "/")
        wait = WebDriverWait(driver, 60)
        wait.until(lambda d: d.find_element(By.TAG_NAME, "body").get_attribute("data-state")
                   == "task")
        env = driver.find_element(By.ID, "env")
        px = env.size["width"] / 20
        demo = page.task(SPLIT, 0)["demos"][0]  # a legal path, clicked cell by cell
        for row, col in demo:
            ActionChains(driver).move_to_element_with_offset(
                env, (col + 0.5) * px - env.size["width"] / 2,
                (row + 0.5) * px - env.size["height"] / 2).click().perform()
        assert driver.find_element(By.ID, "count").text == "16 / 16 cells"
        prior = driver.execute_script("return document.getElementById('prior').toDataURL()")
        driver.find_element(By.ID, "steps").clear()
        driver.find_element(By.ID, "steps").send_keys("3")
        driver.find_element(By.ID, "adapt").click()
        wait.until(lambda d: d.find_element(By.TAG_NAME, "body").get_attribute("data-state")
                   == "adapted")
        adapted = driver.execute_script(
            "return document.getElementById('adapted').toDataURL()")
        assert adapted != prior  # the adapted map is drawn, and is not the prior's
        evd = driver.find_element(By.ID, "evd-adapted-0").text
        assert np.isfinite(float(evd))
        assert driver.find_element(By.ID, "error").text == ""
        # An illegal path is refused with the server's message, shown on the page.
        driver.find_element(By.ID, "clear").click()
        for row, col in [(0, 0), (0, 5)] * 8:
            ActionChains(driver).move_to_element_with_offset(
                env, (col + 0.5) * px - env.size["width"] / 2,
                (row + 0.5) * px - env.size["height"] / 2).click().perform()
        driver.find_element(By.ID, "adapt").click()
        wait.until(lambda d: d.find_element(By.ID, "error").text != "")
        assert "is not a move" in driver.find_element(By.ID, "error").text
    finally:
        driver.quit()


def _random_json(rng, depth=0):
    """A random JSON value: the seeded part of the page's corpus of bad bodies."""
    kind = rng.integers(7 if depth < 3 else 5)
    if kind == 0:
        return None
    if kind == 1:
        return bool(rng.integers(2))
    if kind == 2:
        return int(rng.choice([-(2**63), -1, 0, 1, 19, 20, 10**6, 2**70]))
    if kind == 3:
        return float(rng.choice([-1e300, -0.5, 0.0, 1e-30, 0.05, 7.5, 1e308]))
    if kind == 4:
        return "".join(rng.choice(list("ab\u00e9\u2603 {}[]\"\\\n"), size=rng.integers(4)))
    if kind == 5:
        return [_random_json(rng, depth + 1) for _ in range(rng.integers(4))]
    return {str(_random_json(rng, 3)): _random_json(rng, depth + 1)
            for _ in range(rng.integers(3))}


def test_a_seeded_corpus_of_bad_bodies_gets_one_line_400s_that_name_the_field(
        server, page):
    from conftest import json_mutations

    rng = np.random.default_rng(0)
    demo = page.task(SPLIT, 0)["demos"][0]
    good = {"split": SPLIT, "index": 0, "path": demo, "steps": 1, "lr": 0.05}
    cases = [(name, mutate, name.split()[-1] if name.startswith("drop ")
              else name.split(" = ")[0]) for name, mutate in json_mutations(good)]
    for k in range(20):  # one cell of the path made bad: named by its step
        t, bad = int(rng.integers(len(demo))), _random_json(rng, 2)
        cases.append((f"path cell {k}", lambda b, t=t, v=bad: b["path"].__setitem__(t, v),
                      "path step"))
    for k in range(20):  # one field replaced by a random JSON value
        key, bad = str(rng.choice(list(good))), _random_json(rng)
        cases.append((f"random value {k}", lambda b, k=key, v=bad: b.__setitem__(k, v), None))
    answered = {200: 0, 400: 0}
    for name, mutate, field in cases:
        body = json.loads(json.dumps(good))
        mutate(body)
        status, out = _raw(server, "POST", "/api/adapt", json.dumps(body).encode(),
                           {"Content-Type": "application/json"})
        assert status in answered, (name, status, out)
        answered[status] += 1
        if status == 400:
            assert "\n" not in out["error"] and len(out["error"]) < 300, (name, out)
            if field is not None:
                assert field in out["error"], (name, out["error"])
        else:
            assert np.isfinite(out["evd_adapted"]).all(), name
    assert answered[400] >= 40, answered  # most of the corpus is refused, not all valid
    status, out = _raw(server, "POST", "/api/adapt", json.dumps(good).encode(),
                       {"Content-Type": "application/json"})
    assert status == 200  # and the server still serves


def test_a_bug_answers_a_one_line_500_not_a_400(server, page, monkeypatch, capsys):
    def broken():
        raise ValueError("a bug")

    monkeypatch.setattr(page, "tasks", broken)
    status, out = _raw(server, "GET", "/api/tasks")
    assert status == 500 and out["error"] == "internal error: ValueError: a bug"
    monkeypatch.undo()
    assert _raw(server, "GET", "/api/tasks")[0] == 200
