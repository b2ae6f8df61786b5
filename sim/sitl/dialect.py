"""The swarmguard MAVLink dialect: ``common.xml`` plus ``SWARM_PEER_REPORT``.

The dialect XML (``sim/sitl/swarmguard.xml``, shipped as package data) is
turned into a pymavlink Python module with pymavlink's own generator
(``pymavlink.generator.mavgen``) the first time it is needed, and cached:

- cache folder: ``$SWARMGUARD_CACHE`` or ``$XDG_CACHE_HOME/swarmguard`` or
  ``~/.cache/swarmguard`` (falls back to a temp folder if not writable), file
  ``mavlink/swarmguard_<key>.py`` where ``key`` hashes the XML, pymavlink's
  ``common.xml`` and pymavlink's version, so an edit or upgrade regenerates;
- generation needs no network (``common.xml``, ``standard.xml`` and
  ``minimal.xml`` come from the installed pymavlink) and takes about a second;
- the file is written to a temp name and renamed, so concurrent first uses
  (parallel test runs) never see half a module.

``load()`` returns the module (it is also registered as
``pymavlink.dialects.v20.swarmguard`` and, since mavutil picks the v10 package
unless ``MAVLINK20`` is set, as ``pymavlink.dialects.v10.swarmguard``; so
``mavutil.mavlink_connection(url, dialect="swarmguard")`` works, speaking
MAVLink 2, once ``load()`` has been called in the process).

Standard tools (``swarmguard dialect``, nothing is written into site-packages):

- :func:`run_tool` (``swarmguard dialect run mavlogdump.py --dialect swarmguard x.tlog``,
  ``... run mavproxy.py --dialect swarmguard --master ...``) runs a pymavlink-based script
  in this process with the dialect registered, so its ``--dialect swarmguard`` finds it;
- :func:`export` (``swarmguard dialect export DIR``) writes ``DIR/swarmguard.py`` (a
  standalone module: ``PYTHONPATH=DIR``, ``import swarmguard``) and
  ``DIR/v1.0/{swarmguard,common,standard,minimal}.xml``, the layout pymavlink's ``MDEF``
  expects: with ``MDEF=DIR MAVLINK20=1``, pymavlink itself generates the module the first time
  a tool asks for ``--dialect swarmguard`` -- into its own ``dialects/v20`` folder, so that
  route writes into the pymavlink installation (pymavlink's behaviour, the user's choice).
"""

from __future__ import annotations

import hashlib
import importlib.util
import io
import os
import shutil
import sys
import tempfile
import threading
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path
from types import ModuleType

__all__ = ["DIALECT_NAME", "XML_PATH", "SWARM_PEER_REPORT_ID", "PEER_REPORT_MAX", "cache_dir", "load", "module_path", "export", "run_tool"]

DIALECT_NAME = "swarmguard"
"""Module name of the generated dialect."""
XML_PATH = Path(__file__).with_name("swarmguard.xml")
"""The dialect's message definitions."""
SWARM_PEER_REPORT_ID = 54000
"""MAVLink message id of SWARM_PEER_REPORT."""
PEER_REPORT_MAX = 16
"""Entities per SWARM_PEER_REPORT message."""

_lock = threading.Lock()
_module: ModuleType | None = None


def cache_dir() -> Path:
    """Folder the generated module is cached in (not created here)."""
    env = os.environ.get("SWARMGUARD_CACHE")
    if env:
        return Path(env) / "mavlink"
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base / "swarmguard" / "mavlink"


def _pymavlink_defs() -> Path:
    import pymavlink

    return Path(pymavlink.__file__).parent / "dialects" / "v20"


def _key() -> str:
    import pymavlink

    try:
        from importlib.metadata import version

        pv = version("pymavlink")
    except Exception:  # pragma: no cover - metadata missing
        pv = getattr(pymavlink, "__version__", "unknown")
    h = hashlib.sha256()
    h.update(XML_PATH.read_bytes())
    for name in ("common.xml", "standard.xml", "minimal.xml"):
        p = _pymavlink_defs() / name
        if p.exists():
            h.update(p.read_bytes())
    h.update(pv.encode())
    return h.hexdigest()[:16]


def _generate(target: Path) -> None:
    """Run mavgen on the dialect XML (with pymavlink's includes beside it) into ``target``."""
    from pymavlink.generator import mavgen, mavparse

    with tempfile.TemporaryDirectory(prefix="swarmguard-mavgen-") as tmp:
        tmpd = Path(tmp)
        shutil.copy(XML_PATH, tmpd / XML_PATH.name)
        for name in ("common.xml", "standard.xml", "minimal.xml"):
            src = _pymavlink_defs() / name
            if src.exists():
                shutil.copy(src, tmpd / name)
        out_py = tmpd / f"{DIALECT_NAME}.py"
        opts = mavgen.Opts(str(out_py), wire_protocol=mavparse.PROTOCOL_2_0, language="Python3", validate=False)
        sink = io.StringIO()
        with redirect_stdout(sink), redirect_stderr(sink):
            ok = mavgen.mavgen(opts, [str(tmpd / XML_PATH.name)])
        if not ok or not out_py.exists():
            raise RuntimeError(f"mavgen failed to generate the {DIALECT_NAME} dialect from {XML_PATH}:\n{sink.getvalue()}")
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, part = tempfile.mkstemp(dir=target.parent, prefix=target.stem, suffix=".part")
        os.close(fd)
        shutil.copy(out_py, part)
        os.replace(part, target)


def _module_path() -> Path:
    name = f"{DIALECT_NAME}_{_key()}.py"
    primary = cache_dir() / name
    if primary.exists():
        return primary
    try:
        _generate(primary)
        return primary
    except OSError:
        fallback = Path(tempfile.gettempdir()) / f"swarmguard-{os.getuid() if hasattr(os, 'getuid') else 0}" / name
        if not fallback.exists():
            _generate(fallback)
        return fallback


def _cache_bytecode(path: Path) -> None:
    """Write the generated module's ``__pycache__`` entry once, even where Python writes no bytecode itself
    (``PYTHONDONTWRITEBYTECODE``): compiling its ~1.8 MB of source costs ~0.7 CPU-s in every process that decodes
    MAVLink, loading the cached code ~0.02 s. Where it cannot be written, the import compiles in memory as before."""
    import py_compile

    if os.path.exists(importlib.util.cache_from_source(str(path))):
        return
    try:
        py_compile.compile(str(path), doraise=True)
    except (OSError, py_compile.PyCompileError):
        pass


def load() -> ModuleType:
    """The generated dialect module (``MAVLink``, ``MAVLink_swarm_peer_report_message``, enums...)."""
    global _module
    with _lock:
        if _module is not None:
            return _module
        path = _module_path()
        _cache_bytecode(path)
        full = f"pymavlink.dialects.v20.{DIALECT_NAME}"
        spec = importlib.util.spec_from_file_location(full, path)
        if spec is None or spec.loader is None:  # pragma: no cover
            raise ImportError(f"cannot load generated dialect {path}")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[full] = mod
        try:
            spec.loader.exec_module(mod)
        except Exception:
            del sys.modules[full]
            raise
        # mavutil.set_dialect imports pymavlink.dialects.<v10|v20>.<name> (v10 unless MAVLINK20 is set)
        # and walks the package attributes: register the (MAVLink 2) module under both names.
        import pymavlink.dialects.v10 as v10
        import pymavlink.dialects.v20 as v20

        sys.modules[f"pymavlink.dialects.v10.{DIALECT_NAME}"] = mod
        setattr(v20, DIALECT_NAME, mod)
        setattr(v10, DIALECT_NAME, mod)
        _module = mod
        return mod


def module_path() -> Path:
    """Path of the generated module (generated now if needed)."""
    with _lock:
        return _module_path()


def export(folder: str | os.PathLike) -> list[str]:
    """Write ``swarmguard.py`` and the MDEF layout ``v1.0/*.xml`` into ``folder`` (created if needed);
    returns lines that say what was written and how to use it."""
    out = Path(folder)
    (out / "v1.0").mkdir(parents=True, exist_ok=True)
    src = module_path()
    shutil.copy(src, out / f"{DIALECT_NAME}.py")
    shutil.copy(XML_PATH, out / "v1.0" / XML_PATH.name)
    for name in ("common.xml", "standard.xml", "minimal.xml"):
        p = _pymavlink_defs() / name
        if p.exists():
            shutil.copy(p, out / "v1.0" / name)
    return [
        f"wrote {out / (DIALECT_NAME + '.py')} and {out / 'v1.0'}/{{{XML_PATH.name},common.xml,standard.xml,minimal.xml}}",
        f"python: PYTHONPATH={out} python -c 'import {DIALECT_NAME} as sg; mav = sg.MAVLink(None)'",
        f"pymavlink tools without swarmguard: MDEF={out} MAVLINK20=1 mavlogdump.py --dialect {DIALECT_NAME} FILE.tlog"
        "  (pymavlink then writes the generated module into its own dialects folder once)",
        f"or, writing nothing anywhere: swarmguard dialect run mavlogdump.py --dialect {DIALECT_NAME} FILE.tlog",
    ]


def run_tool(argv: list[str]) -> int:
    """Run the pymavlink-based Python script ``argv[0]`` (a path, or a name on PATH such as ``mavlogdump.py``)
    with ``argv[1:]`` in this process, after registering the dialect; returns its exit status."""
    import runpy

    if not argv:
        raise ValueError("no tool given")
    tool = argv[0]
    path = tool if os.path.sep in tool and Path(tool).exists() else shutil.which(tool)
    if path is None or not Path(path).exists():
        raise ValueError(f"{tool}: not found (a pymavlink tool such as mavlogdump.py or mavproxy.py, on PATH or as a path)")
    os.environ.setdefault("MAVLINK20", "1")
    load()
    old_argv = sys.argv
    sys.argv = [str(path), *argv[1:]]
    try:
        runpy.run_path(str(path), run_name="__main__")
    except SystemExit as exc:
        code = exc.code
        return code if isinstance(code, int) else (0 if code is None else 1)
    finally:
        sys.argv = old_argv
    return 0
