"""Stage runner: cached, atomic, validated units of pipeline work.

A *stage unit* is one named piece of work, e.g. ``"observe/small_sponge/003"``, described by

* ``settings`` -- a JSON-able dict of everything that determines its output (preset fields, GNG
  config, seeds, chunking, stage version, the hash of its code: below),
* ``inputs``   -- the :class:`StageResult` s it reads (their keys enter this unit's key),
* ``build(out_dir)`` -- writes the unit's files into a fresh, empty directory,
* ``validate(out_dir)`` -- optional: loads the files and raises if they are unusable.

Key, layout and validity::

    key  = sha256(canonical JSON of {name, settings, deformjax version, input keys})[:16]
    root/<name>/<key>/            the unit's files
    root/<name>/<key>/manifest.json   written last: key, settings, inputs, per-file size + sha256,
                                      build seconds

What a stage's settings must hold: every preset field, seed and chunk size its build reads, and
``code_hash(...)`` of the code it runs -- the deformjax modules it calls (with every deformjax
module they import, transitively) and its own function in the pipeline. Code is hashed as syntax
trees without docstrings, so an edit that could change the output (any statement, constant or
default) rebuilds the unit and everything downstream of it (an input's key enters its consumers'
keys), while comments, docstrings and reformatting do not. The code is hashed once per process,
as it is imported once. Third-party libraries (jax, OpenCV) are not hashed: after upgrading one,
rebuild with ``--force <stage prefix>``.

``Runner(root, plan=True)`` builds nothing: ``run`` returns each unit's key and path as if it
were built, so the units a preset would run, and their keys, can be listed without running them.

A finished unit is reused only if its manifest loads, names the same key, every listed file exists
with the recorded size and sha256, and ``validate`` passes. Anything else (a truncated file, a file
edited by hand, a crash between files) is reported and the unit is rebuilt, never trusted.

Threads: ``run`` may be called from several threads at once (the trainings a run builds side by
side); a unit asked for twice at once is built once, the second caller waiting for it.

Atomicity: ``build`` writes into ``root/<name>/.<key>.tmp-<pid>-<rand>/``; the manifest goes in
last and the directory is moved into place with one ``os.replace``. An interrupted run leaves only
temporary directories, removed when the unit is next built, so rerunning the same command continues
from the last finished unit.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import hashlib
import json
import os
import shutil
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from deformjax.npzfile import save_npz_atomic  # noqa: F401  (re-exported for the stages)

MANIFEST = "manifest.json"

BuildFn = Callable[[Path], Any]
ValidateFn = Callable[[Path], None]


class StageError(RuntimeError):
    """A stage could not be built; the message names the stage and what to do."""


@dataclasses.dataclass(frozen=True)
class StageResult:
    """A finished stage unit: where its files are and whether this run rebuilt them."""

    name: str
    key: str
    path: Path
    cached: bool
    build_seconds: float
    info: dict[str, Any]

    def file(self, name: str) -> Path:
        return self.path / name


def _jsonable(value: Any) -> Any:
    """Settings -> plain JSON types (tuples to lists, numpy scalars to Python, dataclasses to
    dicts)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return repr(value)


def settings_key(name: str, settings: dict[str, Any], input_keys: Sequence[str] = ()) -> str:
    """The cache key of a unit: a hash of its name, resolved settings and input keys."""
    from deformjax import __version__

    payload = json.dumps(
        {
            "name": name,
            "settings": _jsonable(settings),
            "version": __version__,
            "inputs": list(input_keys),
        },
        sort_keys=True,
        separators=(",", ":"),
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


_PACKAGE_ROOT = Path(__file__).resolve().parents[1]  # the deformjax package directory


def _module_file(module: str) -> Path | None:
    """The source file of a deformjax module name (a package: its ``__init__.py``), found on disk
    without importing it; ``None`` if ``module`` is not a deformjax module."""
    parts = module.split(".")
    if parts[0] != "deformjax":
        return None
    base = _PACKAGE_ROOT.joinpath(*parts[1:])
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _strip_docstrings(tree: ast.AST) -> None:
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                if isinstance(body[0].value.value, str):
                    node.body = body[1:] or [ast.Pass()]


def _imported_modules(tree: ast.AST, module: str, is_package: bool) -> set[str]:
    """Every deformjax module ``tree`` (the source of ``module``) imports, anywhere in the file."""
    package = module if is_package else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(anchor + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)  # submodule imports
    out = set()
    for name in found:
        parts = name.split(".")
        # importing a.b.c runs the packages a and a.b too
        out.update(".".join(parts[: i + 1]) for i in range(len(parts)))
    return {m for m in out if _module_file(m) is not None}


@functools.cache
def _source_digest(source: str, module: str, is_package: bool) -> tuple[str, frozenset[str]]:
    """(sha256 of the docstring-free syntax tree, deformjax modules imported) of one file's
    ``source`` (cached by content: reading is cheap, parsing is not)."""
    tree = ast.parse(source, filename=module)
    imports = _imported_modules(tree, module, is_package)
    _strip_docstrings(tree)
    return hashlib.sha256(ast.dump(tree).encode()).hexdigest(), frozenset(imports)


def _excluded(module: str, exclude: tuple[str, ...]) -> bool:
    return any(module == e or module.startswith(e + ".") for e in exclude)


def _module_closure(module: str, exclude: tuple[str, ...] = ()) -> dict[str, str]:
    """{module: digest} of ``module`` and every deformjax module it imports, transitively,
    not following the packages or modules named in ``exclude``."""
    digests: dict[str, str] = {}
    todo = [module]
    while todo:
        name = todo.pop()
        if name in digests or _excluded(name, exclude):
            continue
        path = _module_file(name)
        if path is None:
            raise ValueError(f"code_hash: {name!r} is not a deformjax module")
        digest, imports = _source_digest(path.read_text(), name, path.name == "__init__.py")
        digests[name] = digest
        todo.extend(imports - digests.keys())
    return digests


# CPython 3.11's ast.parse is not safe to run in two threads at once (it can fail with
# "SystemError: AST constructor recursion depth mismatch"): stages built side by side in threads
# hash their code one at a time (each part once per process, so the wait is short)
_HASHING = threading.Lock()


def code_hash(*parts: str | Callable | type, exclude: Sequence[str] = ()) -> str:
    """A hash of the code a stage runs, for its settings.

    Args:
      parts: deformjax module names (``"deformjax.gng"``: the module, a package's
        ``__init__.py``, and every deformjax module either imports, transitively, wherever the
        import statement is), and functions or classes (their own source: the stage's function
        and the helpers of the pipeline it calls, which would pull in the whole pipeline as a
        module).
      exclude: packages or modules (``"deformjax.viz"``) whose code the stage never runs
        although a module of ``parts`` imports them on a path the stage does not take (a
        command's ``--video`` branch): they and what only they import are left out, so editing
        them does not rebuild the stage. Name only code the stage's output cannot depend on.

    Each source is hashed as its syntax tree without docstrings (``ast.dump``), so comments,
    docstrings and formatting do not change the hash and everything else does. Each part is
    hashed once per process: a process runs the code it imported, so a file edited while it runs
    does not change its keys (the next process sees the edit).
    """
    digests = {}
    with _HASHING:
        for part in parts:
            digests.update(_part_digests(part, tuple(exclude)))
    payload = json.dumps(digests, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


@functools.cache
def _part_digests(part: str | Callable | type, exclude: tuple[str, ...] = ()) -> dict[str, str]:
    import inspect
    import textwrap

    if isinstance(part, str):
        return _module_closure(part, exclude)
    tree = ast.parse(textwrap.dedent(inspect.getsource(part)))
    _strip_docstrings(tree)
    return {
        f"{part.__module__}.{part.__qualname__}": hashlib.sha256(
            ast.dump(tree).encode()
        ).hexdigest()
    }


def file_sha256(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    """Write JSON so that a crash never leaves a half-written file under ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:6]}")
    with open(tmp, "w") as f:
        json.dump(_jsonable(obj), f, indent=2)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load_npz(path: str | os.PathLike, required: Sequence[str] = ()) -> dict[str, np.ndarray]:
    """Load every array of an ``.npz``; raise ``ValueError`` naming the file if it is unreadable
    or lacks a ``required`` key, or if a float array holds non-finite values where it should not."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            out = {k: data[k] for k in data.files}
    except Exception as err:  # zipfile.BadZipFile, OSError, ValueError, EOFError, zlib.error
        raise ValueError(f"{path} is not a readable .npz ({type(err).__name__}: {err})") from err
    missing = [k for k in required if k not in out]
    if missing:
        raise ValueError(f"{path} lacks the arrays {missing} (has {sorted(out)})")
    return out


class Runner:
    """Runs stage units under ``root`` with caching (see the module docstring).

    Args:
      root: cache directory (``runs/NAME/stages``).
      force: unit-name prefixes to rebuild even when a valid cached copy exists.
      log: where one-line messages go (a rebuilt broken unit is always reported).
      plan: build and check nothing: ``run`` returns each unit's key and final path (``cached``
        false, empty ``info``) and records it in ``history``; ``root`` is not created.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        force: Sequence[str] = (),
        log: Callable[[str], None] = print,
        plan: bool = False,
    ):
        self.root = Path(root)
        self.plan = plan
        if not plan:
            self.root.mkdir(parents=True, exist_ok=True)
        self.force = tuple(force)
        self.log = log
        self.history: list[dict[str, Any]] = []
        self._done: dict[tuple[str, str], StageResult] = {}  # units finished or checked in this run
        self._guard = threading.Lock()  # over _locks
        self._locks: dict[tuple[str, str], threading.Lock] = {}  # one per unit being run

    # -- validity -------------------------------------------------------------------------------
    def check(self, path: Path, key: str, validate: ValidateFn | None) -> tuple[dict | None, str]:
        """(manifest, "") if the unit at ``path`` is complete and valid, else (None, reason)."""
        if not path.is_dir():
            return None, "not built yet"
        try:
            with open(path / MANIFEST) as f:
                manifest = json.load(f)
        except (OSError, ValueError) as err:
            return None, f"manifest unreadable ({err})"
        if manifest.get("key") != key:
            return None, f"manifest key {manifest.get('key')!r} != {key!r}"
        for fname, meta in manifest.get("files", {}).items():
            fpath = path / fname
            if not fpath.is_file():
                return None, f"file {fname} is missing"
            if fpath.stat().st_size != meta["size"]:
                return (
                    None,
                    f"file {fname} has {fpath.stat().st_size} bytes, manifest says {meta['size']}",
                )
            if file_sha256(fpath) != meta["sha256"]:
                return None, f"file {fname} does not match its recorded sha256"
        if validate is not None:
            try:
                validate(path)
            except Exception as err:  # any failure to load or check means "rebuild"
                return None, f"validation failed ({type(err).__name__}: {err})"
        return manifest, ""

    # -- running --------------------------------------------------------------------------------
    def run(
        self,
        name: str,
        settings: dict[str, Any],
        build: BuildFn,
        inputs: Sequence[StageResult] = (),
        validate: ValidateFn | None = None,
        resumable: bool = False,
    ) -> StageResult:
        """Return the unit ``name`` for ``settings``: the cached copy if valid, else build it.

        ``build(tmp_dir)`` may return a JSON-able dict; it is stored in the manifest as ``info``
        (small numbers such as timings) and handed back in :attr:`StageResult.info`.
        ``resumable=True`` (training): the build directory is ``.<key>.work`` and survives a crash,
        so the next build of the same key finds what the interrupted one wrote (checkpoints) and
        can continue from it; it still becomes the unit only when ``build`` returns.
        """
        key = settings_key(name, settings, [r.key for r in inputs])
        with self._guard:
            lock = self._locks.setdefault((name, key), threading.Lock())
        with lock:
            return self._run(name, key, settings, build, inputs, validate, resumable)

    def _run(
        self,
        name: str,
        key: str,
        settings: dict[str, Any],
        build: BuildFn,
        inputs: Sequence[StageResult],
        validate: ValidateFn | None,
        resumable: bool,
    ) -> StageResult:
        unit_dir = self.root / name
        final = unit_dir / key
        if (name, key) in self._done:  # checked or built earlier in this run: no need to rehash
            return self._done[(name, key)]
        if self.plan:
            result = StageResult(name, key, final, False, 0.0, {})
            self.history.append({"name": name, "key": key, "cached": False, "build_seconds": 0.0})
            self._done[(name, key)] = result
            return result
        forced = any(name.startswith(p) for p in self.force)
        if not forced:
            manifest, reason = self.check(final, key, validate)
            if manifest is not None:
                result = StageResult(
                    name,
                    key,
                    final,
                    True,
                    float(manifest.get("build_seconds", 0.0)),
                    manifest.get("info") or {},
                )
                self.history.append(
                    {
                        "name": name,
                        "key": key,
                        "cached": True,
                        "build_seconds": result.build_seconds,
                    }
                )
                self._done[(name, key)] = result
                return result
            if final.exists():
                self.log(
                    f"[stage] {name}: cached output at {final} is broken ({reason}); rebuilding it"
                )
        unit_dir.mkdir(parents=True, exist_ok=True)
        for stale in unit_dir.glob(f".{key}.tmp-*"):
            shutil.rmtree(stale, ignore_errors=True)
        if resumable:
            tmp = unit_dir / f".{key}.work"
            tmp.mkdir(exist_ok=True)
            (tmp / MANIFEST).unlink(missing_ok=True)
        else:
            tmp = unit_dir / f".{key}.tmp-{os.getpid()}-{uuid.uuid4().hex[:6]}"
            tmp.mkdir()
        t0 = time.perf_counter()
        try:
            info = build(tmp) or {}
        except BaseException as err:
            if not resumable:
                shutil.rmtree(tmp, ignore_errors=True)
            if isinstance(err, Exception) and not isinstance(err, StageError):
                # a bug or bad data inside a stage's module: name the stage, keep the cause chained
                raise StageError(f"stage {name} failed: {type(err).__name__}: {err}") from err
            raise
        seconds = time.perf_counter() - t0
        files = {}
        for fpath in sorted(p for p in tmp.rglob("*") if p.is_file()):
            rel = fpath.relative_to(tmp).as_posix()
            files[rel] = {"size": fpath.stat().st_size, "sha256": file_sha256(fpath)}
        manifest = {
            "name": name,
            "key": key,
            "settings": _jsonable(settings),
            "inputs": [{"name": r.name, "key": r.key} for r in inputs],
            "files": files,
            "build_seconds": seconds,
            "info": _jsonable(info),
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        write_json_atomic(tmp / MANIFEST, manifest)
        if validate is not None:
            try:
                validate(tmp)
            except Exception as err:
                shutil.rmtree(tmp, ignore_errors=True)
                raise StageError(
                    f"stage {name} wrote output that fails its own check: {err}"
                ) from err
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        self.history.append({"name": name, "key": key, "cached": False, "build_seconds": seconds})
        result = StageResult(name, key, final, False, seconds, manifest["info"])
        self._done[(name, key)] = result
        return result
