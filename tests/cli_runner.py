"""Console commands run as ``python -m MODULE ARGS`` runs them, forked from a server that has
imported the project and its heavy dependencies once (multiprocessing's forkserver).

Each command still gets a process of its own (its own globals, file descriptors, exit code
and stdout/stderr, inherited by the processes it starts), but not a fresh interpreter that
imports torch, OpenCV, pandas and trimesh again: that import is most of a short command's
run.  ``fresh=True`` runs a real ``python -m`` instead (the entry points' own test)."""

from __future__ import annotations

import importlib.util
import multiprocessing as mp
import os
import runpy
import subprocess
import sys
import tempfile
from pathlib import Path

# The command modules the tests run, imported once by the server (and everything they import).
COMMANDS = ["labkit.apps.cli", "labkit.apps.demo", "chinet.cli", "eval.cli", "eval.ablate"]
# What their steps import only when a step runs (so that `--help` stays light): worth the
# server's start where the tests run steps (the integration tier), so that each command and
# frame-pool worker does not import them again; not for the fast tier's refusals alone.
STEPS = ["torch", "matplotlib.pyplot", "calib.pipeline", "labkit.mocap.ingest",
         "labkit.imaging.align", "labkit.imaging.mask", "labkit.imaging.register",
         "labkit.sim.synth", "labkit.sim.score", "chinet.train", "eval.report", "eval.sequences"]
TIMEOUT_S = 600

os.environ.setdefault("MPLBACKEND", "Agg")  # what the commands select; the server has no display
_forkserver = mp.get_context("forkserver")
_forkserver.set_forkserver_preload(COMMANDS)


def preload_steps() -> None:
    """Have the server, when it starts, import the steps' modules too (``STEPS``)."""
    _forkserver.set_forkserver_preload(COMMANDS + STEPS)


def _run_module(module: str, argv: list[str], cwd: str, env: dict, out: str, err: str,
                cores: set[int] | None):
    """The child: the caller's environment, folder and cores (the server's may be more),
    stdout and stderr to files (by file descriptor, so what the command's own children and
    C libraries print goes there too), then the module as ``__main__``."""
    if cores:
        os.sched_setaffinity(0, cores)
    os.environ.clear()
    os.environ.update(env)
    os.chdir(cwd)
    for fd, path in ((1, out), (2, err)):
        f = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(f, fd)
        os.close(f)
    spec = importlib.util.find_spec(module)
    # The server imported it as a module; runpy warns unless __main__ starts from scratch.
    sys.modules.pop(f"{module}.__main__" if spec.submodule_search_locations else module, None)
    sys.argv = [module, *argv]
    runpy.run_module(module, run_name="__main__", alter_sys=True)


def run_cli(args: list[str], cwd=None, env=None, fresh: bool = False
            ) -> subprocess.CompletedProcess:
    """Run ``python -m args[0] args[1:]``; returns a CompletedProcess (text)."""
    full_env = dict(os.environ, **(env or {}))
    if fresh:
        return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True,
                              cwd=cwd, env=full_env, timeout=TIMEOUT_S)
    with tempfile.TemporaryDirectory(prefix="cli-") as tmp:
        out, err = Path(tmp, "stdout"), Path(tmp, "stderr")
        child = _forkserver.Process(target=_run_module, args=(
            args[0], list(args[1:]), str(cwd or os.getcwd()), full_env, str(out), str(err),
            os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None))
        child.start()
        child.join(TIMEOUT_S)
        if child.exitcode is None:
            child.kill()
            child.join()
            raise subprocess.TimeoutExpired(["python", "-m", *args], TIMEOUT_S)
        return subprocess.CompletedProcess(["python", "-m", *args], child.exitcode,
                                           out.read_text(), err.read_text())
