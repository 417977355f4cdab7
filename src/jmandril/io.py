"""Files: atomic writes (an interrupted run never leaves a half-written file) and
deterministic, row-readable npz archives for data sets."""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import json
import os
import shutil
import tarfile
import tempfile
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yields a temporary path beside `path`; renames it onto `path` on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes files private; results are not
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def check_output(path: str | os.PathLike, kind: str, what: str = "--out") -> None:
    """Checks, before any work, that `path` can be written as a "file" or a "dir":
    not the other kind where it exists, under no file, and in a writable directory.
    Raises ValueError (or PermissionError) with one line that names the path."""
    if kind not in ("file", "dir"):
        raise ValueError(f"kind must be 'file' or 'dir', got {kind!r}.")
    path = Path(path)
    if path.exists():
        if kind == "file" and path.is_dir():
            raise ValueError(f"{what} {path} is a directory; give a file's path, such as "
                             f"{path / 'out.png'}.")
        if kind == "dir" and not path.is_dir():
            raise ValueError(f"{what} {path} is a file; give a directory.")
    parent = path if kind == "dir" and path.is_dir() else path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"{what} {path} lies under {parent}, which is a file.")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise PermissionError(f"{what} {path}: cannot write in {parent} (permission denied).")
    try:  # os.access says yes to root, and knows nothing of read-only mounts: try it
        with tempfile.TemporaryFile(dir=parent):
            pass
    except OSError as err:
        raise PermissionError(f"{what} {path}: cannot write in {parent} "
                              f"({err.strerror or err}).") from None


def require(module: str, extra: str):
    """Imports an optional dependency, or raises ImportError saying which extra brings
    it (`pip install 'jmandril[EXTRA]'`)."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise ImportError(f"{module} is not installed; pip install 'jmandril[{extra}]' "
                          "brings it.") from None


def write_json(path: str | os.PathLike, obj) -> None:
    """Writes `obj` as JSON atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")


def write_text(path: str | os.PathLike, text: str) -> None:
    """Writes `text` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Yields a temporary directory beside `path`; renames it onto `path` on success.

    Raises FileExistsError if `path` exists: a data set is never overwritten.
    """
    path = Path(path)
    if path.exists():
        raise FileExistsError(f"{path} already exists; remove it or choose another --out.")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.tmp-"))
    tmp.chmod(0o755)  # mkdtemp makes it private; a data set is meant to be shared
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)


def pack_dir(src: str | os.PathLike, dest: str | os.PathLike,
             skip: tuple[str, ...] = ()) -> None:
    """Writes directory `src` as a gzipped tar at `dest`, atomically, leaving out the
    top-level entries named in `skip`; `unpack_dir` restores it."""
    src = Path(src)
    with atomic_path(dest) as tmp, tarfile.open(tmp, "w:gz") as tar:
        for entry in sorted(src.iterdir()):
            if entry.name not in skip:
                tar.add(entry, arcname=entry.name)


def unpack_dir(src: str | os.PathLike, dest: str | os.PathLike) -> None:
    """Restores a `pack_dir` archive into `dest`, which must not exist: extracted beside
    it, then renamed onto it. Raises DataError (naming `src`) on a damaged archive or
    one whose members would land outside `dest`."""
    if Path(dest).exists():
        raise FileExistsError(f"{dest} already exists; remove it to unpack {src} there.")
    try:
        with atomic_dir(dest) as tmp, tarfile.open(src, "r:gz") as tar:
            members = tar.getmembers()
            bad = [m.name for m in members if m.name.startswith(("/", "\\")) or ".." in
                   Path(m.name).parts or not (m.isfile() or m.isdir())]
            if bad:
                raise tarfile.TarError(f"members outside the run or not plain files: {bad}")
            safe = {"filter": "data"} if hasattr(tarfile, "data_filter") else {}
            tar.extractall(tmp, members=members, **safe)
    except (tarfile.TarError, OSError, EOFError) as err:
        raise DataError(f"{src} is not a packed run ({err}); remove it to train that run "
                        "again.") from None


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> str:
    """Writes an uncompressed npz with fixed timestamps; returns its sha256."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as zf:
        for name in sorted(arrays):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arrays[name]),
                                      allow_pickle=False)
            zf.writestr(zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0)),
                        buf.getvalue())
    return sha256(path)


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def read_npz_rows(path: Path, rows: np.ndarray | None) -> dict[str, np.ndarray]:
    """Reads every array of an uncompressed npz, or only `rows` of its leading axis.

    With `rows`, each member is memory-mapped in place (the archive is stored, not
    deflated), so only those rows are read from disk.
    """
    if rows is None:
        with np.load(path, allow_pickle=False) as z:
            return {k[:-4] if k.endswith(".npy") else k: z[k] for k in z.files}
    out = {}
    with zipfile.ZipFile(path) as zf, open(path, "rb") as f:
        for info in zf.infolist():
            if info.compress_type != zipfile.ZIP_STORED:
                raise ValueError(f"member {info.filename} is compressed")
            f.seek(info.header_offset + 26)
            name_len, extra_len = np.frombuffer(f.read(4), "<u2")
            f.seek(info.header_offset + 30 + int(name_len) + int(extra_len))
            version = np.lib.format.read_magic(f)
            read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                           else np.lib.format.read_array_header_2_0)
            shape, fortran, dtype = read_header(f)
            if fortran or dtype.hasobject:
                raise ValueError(f"member {info.filename} is not a C-ordered plain array")
            if not shape or (np.size(rows) and shape[0] <= np.max(rows)):
                raise ValueError(f"member {info.filename} has shape {shape}, too few rows")
            mapped = np.memmap(path, dtype, "r", offset=f.tell(), shape=shape)
            out[info.filename.removesuffix(".npy")] = np.asarray(mapped[rows])
            del mapped
    return out




class DataError(ValueError):
    """A data set on disk is missing, old, truncated, corrupt or foreign."""


def read_manifest(root: str | os.PathLike, *, fmt: str, version: int, name: str,
                  command: str, fields: dict | None = None,
                  split_fields: dict | None = None, splits: tuple[str, ...] = ()) -> dict:
    """Reads and checks a data set's manifest.json; raises DataError naming the problem.

    Args:
      fmt, version: the format name and the version this code reads.
      name: the data set's name in messages ("SpriteWorld").
      command: the CLI that regenerates it ("jmandril data spriteworld").
      fields: top-level key -> the type it must have (ints are not bools).
      split_fields: key -> type, for every entry of the manifest's "splits" object.
      splits: the entries "splits" must hold (a data set is whole or refused).
    """
    root = Path(root)
    hint = f"regenerate it with `{command} --out {root}`"
    path = root / "manifest.json"
    if not path.is_file() and (root / "run.json").is_file():  # a run given for its data
        try:
            data = json.loads((root / "run.json").read_text()).get("data")
        except (ValueError, AttributeError, OSError):
            data = None
        where = f"; it was trained on {data}" if isinstance(data, str) else ""
        raise DataError(f"{root} is a training run, not a {name} data set{where}; give the "
                        "data set's directory.")
    if not path.is_file():
        raise DataError(f"{root} is not a {name} data set (no manifest.json); {hint}.")
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DataError(f"{path} is corrupt ({err}); {hint}.") from err
    if not isinstance(manifest, dict) or manifest.get("format") != fmt:
        raise DataError(f"{path} is not a {fmt} manifest; {hint}.")
    found = manifest.get("version")
    if type(found) is not int or found != version:  # True == 1, but is no version
        raise DataError(f"{root} has format version {found!r}, this jmandril "
                        f"reads version {version!r}; {hint}.")
    _check_fields(manifest, fields or {}, path, hint)
    if split_fields:
        _check_fields(manifest, {"splits": dict}, path, hint)
        if not manifest["splits"]:
            raise DataError(f"{path}: splits is empty; {hint}.")
        missing = [s for s in splits if s not in manifest["splits"]]
        if missing:
            raise DataError(f"{path}: splits.{missing[0]} is missing; {hint}.")
        for split, entry in manifest["splits"].items():
            if not isinstance(entry, dict):
                raise DataError(f"{path}: splits.{split} must be an object, got "
                                f"{type(entry).__name__}; {hint}.")
            _check_fields(entry, split_fields, path, hint, prefix=f"splits.{split}.")
    return manifest


def _check_fields(obj: dict, fields: dict, path: Path, hint: str, prefix: str = "") -> None:
    """fields: key -> a type, or (type, low) / (type, low, high) for a number in a range
    (inclusive); ints are not bools, and a float field takes any finite number."""
    for key, spec in fields.items():
        tp, *bounds = spec if isinstance(spec, tuple) else (spec,)
        if key not in obj:
            raise DataError(f"{path}: {prefix}{key} is missing; {hint}.")
        value = obj[key]
        ok = (isinstance(value, tp) and not (tp is int and isinstance(value, bool))
              if tp is not float else
              isinstance(value, (int, float)) and not isinstance(value, bool)
              and np.isfinite(value))
        if not ok:
            raise DataError(f"{path}: {prefix}{key} must be {getattr(tp, '__name__', tp)}, got "
                            f"{value!r}; {hint}.")
        low, high = (list(bounds) + [None, None])[:2]
        if (low is not None and value < low) or (high is not None and value > high):
            span = f">= {low}" if high is None else f"in [{low}, {high}]"
            raise DataError(f"{path}: {prefix}{key} must be {span}, got {value!r}; {hint}.")


@dataclasses.dataclass(frozen=True)
class Member:
    """What one npz member must be: its shape, dtype and (optionally) value range,
    inclusive; float members must also be finite."""

    shape: tuple[int, ...]
    dtype: np.dtype
    low: float | None = None
    high: float | None = None


def check_members(path: Path, arrays: dict[str, np.ndarray], layout: dict[str, Member],
                  hint: str) -> None:
    """Checks that `arrays` (read from `path`) hold every member of `layout` with its
    shape, dtype and range; raises DataError naming the file and the member."""
    missing = sorted(set(layout) - set(arrays))
    if missing:
        raise DataError(f"{path} lacks arrays {missing}; {hint}.")
    for name, want in layout.items():
        a = arrays[name]
        if a.shape != tuple(want.shape) or a.dtype != np.dtype(want.dtype):
            raise DataError(f"{path}: {name} has shape {a.shape} {a.dtype}, expected "
                            f"{tuple(want.shape)} {np.dtype(want.dtype)}; {hint}.")
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            raise DataError(f"{path}: {name} holds values that are not finite; {hint}.")
        if a.size == 0 or (want.low is None and want.high is None):
            continue
        lo, hi = a.min(), a.max()
        if (want.low is not None and lo < want.low) or (want.high is not None and hi > want.high):
            raise DataError(f"{path}: {name} holds values in [{lo}, {hi}], outside "
                            f"[{want.low}, {want.high}]; {hint}.")


COMPILE_CACHE_ENV = "JMANDRIL_COMPILE_CACHE"


def enable_compile_cache() -> str | None:
    """Turns on JAX's persistent compilation cache for this process; returns its folder.

    A later run of the same programs (a resumed training, the next seed's evaluation,
    a benchmark run again) loads them instead of compiling: on XLA:CPU that saves the
    compile's seconds to minutes and about 0.1 GB of peak memory (the cpu CNN's
    meta-step, docs/benchmarks.md). The folder: $JMANDRIL_COMPILE_CACHE, else
    $JAX_COMPILATION_CACHE_DIR (JAX's own setting, left as it is), else
    $XDG_CACHE_HOME/jmandril/xla (by default ~/.cache/jmandril/xla).
    JMANDRIL_COMPILE_CACHE=0 sets none (None; JAX's own variable, if set, still
    applies). A cached
    program is keyed by its HLO, the compile options, the backend and the jax version,
    so a stale entry is never used. Call it before the first compile.
    """
    import jax

    wanted = os.environ.get(COMPILE_CACHE_ENV, "")
    if wanted.lower() in ("0", "off", "false", "no"):
        return None
    if not wanted and os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return os.environ["JAX_COMPILATION_CACHE_DIR"]
    home = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    folder = wanted or os.path.join(home, "jmandril", "xla")
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError:
        return None  # an unwritable cache only costs the compile, as without one
    if not os.access(folder, os.W_OK):
        return None
    jax.config.update("jax_compilation_cache_dir", folder)
    return folder
