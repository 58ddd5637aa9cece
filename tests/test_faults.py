"""Faults injected into real runs on the mini capture: Ctrl-C at random points of a
multi-sequence step, and two writers at once.  After each: no temporary file, every
sequence holds either its old outputs or a complete new set, and the rerun succeeds."""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from labkit.core.errors import LabError
from labkit.core.options import RunOptions
from labkit.imaging.align import align_dataset
from labkit.imaging.mask import MaskOptions, mask_dataset

SEQS = ("00", "01", "02", "03")


def _digest(folder: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(folder)).encode() + p.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def masked(mini_masked, tmp_path_factory):
    """A copy of the mini capture with truth poses, aligned and masked (dilate 0); each
    test leaves it aligned and masked as it found it."""
    return Path(shutil.copytree(mini_masked, tmp_path_factory.mktemp("faults") / "CITY"))


def test_ctrl_c_anywhere_in_mask_leaves_old_or_new_and_says_which(masked, tmp_path):
    old = {s: _digest(masked / s / "mask") for s in SEQS}
    saved = tmp_path / "old"
    for s in SEQS:
        for d in ("mask", "masked"):
            shutil.copytree(masked / s / d, saved / s / d)
    reference = tmp_path / "ref"
    shutil.copytree(masked, reference)
    mask_dataset(reference, options=MaskOptions(dilate=2), run=RunOptions(progress=False))
    new = {s: _digest(reference / s / "mask") for s in SEQS}
    assert all(old[s] != new[s] for s in SEQS)
    rng = np.random.default_rng(0)
    for delay in sorted(rng.uniform(0.0, 5.0, 3)):
        proc = subprocess.Popen([sys.executable, "-m", "labkit.apps.cli", "mask", "--data",
                                 str(masked), "--dilate", "2", "--workers", "1", "-q"],
                                stderr=subprocess.PIPE, text=True)
        # From the moment the step holds the dataset (before that the interpreter is still
        # importing, where a Ctrl-C is Python's own), a random time into it.
        _wait_for_lock(masked, proc)
        time.sleep(delay)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
        assert "Traceback" not in err, err
        if proc.returncode == 130:
            assert "interrupted; sequences updated:" in err, err
        elif proc.returncode == -signal.SIGINT:
            # The signal came as the interpreter shut down, after the step had finished.
            assert all(_digest(masked / s / "mask") == new[s] for s in SEQS)
        else:
            assert proc.returncode == 0, err
        assert not [p for p in masked.rglob("*") if ".tmp" in p.name]
        for s in SEQS:
            assert _digest(masked / s / "mask") in (old[s], new[s]), s
        for s in SEQS:  # back to the old state for the next interrupt
            for d in ("mask", "masked"):
                shutil.rmtree(masked / s / d)
                shutil.copytree(saved / s / d, masked / s / d)
    mask_dataset(masked, options=MaskOptions(dilate=2), run=RunOptions(progress=False))
    assert {s: _digest(masked / s / "mask") for s in SEQS} == new  # the rerun completes it
    for s in SEQS:
        for d in ("mask", "masked"):
            shutil.rmtree(masked / s / d)
            shutil.copytree(saved / s / d, masked / s / d)


def _wait_for_lock(dataset: Path, proc) -> None:
    lock = dataset / ".labkit.lock"
    for _ in range(600):
        if lock.is_file() and lock.read_text().strip() or proc.poll() is not None:
            return
        time.sleep(0.05)


def test_two_writers_at_once_the_second_is_refused(masked):
    proc = subprocess.Popen([sys.executable, "-m", "labkit.apps.cli", "mask", "--data",
                             str(masked), "--workers", "1", "-q"], stderr=subprocess.PIPE,
                            text=True)
    try:
        _wait_for_lock(masked, proc)
        with pytest.raises(LabError, match=rf"`labkit mask` \(pid {proc.pid}\) is writing"):
            align_dataset(masked, run=RunOptions(progress=False))
    finally:
        proc.wait(timeout=300)
    assert proc.returncode == 0, proc.stderr.read()
    align_dataset(masked, run=RunOptions(progress=False))  # free again


def test_a_write_the_system_refuses_leaves_the_old_outputs(masked, monkeypatch):
    """A full disk (or a read-only folder: as root no mode bit refuses, so the error is
    injected) while align writes a sequence: the old aligned frames stay, nothing is left
    behind, and the message names the sequence."""
    before = _digest(masked / "02" / "lwir_aligned")
    real = os.replace

    def refuse(src, dst, *a, **k):
        if Path(dst).name == "lwir_aligned" and Path(src).name.endswith(".tmp"):
            raise OSError(28, "No space left on device", str(src))
        return real(src, dst, *a, **k)

    monkeypatch.setattr(os, "replace", refuse)
    with pytest.raises(OSError) as e:
        align_dataset(masked, run=RunOptions(seqs=["02"], progress=False))
    assert e.value.filename == str(masked / "02" / "lwir_aligned")
    assert _digest(masked / "02" / "lwir_aligned") == before
    assert not [p for p in masked.rglob("*") if ".tmp" in p.name or p.name.endswith(".old")]
