"""RunOptions.sequence_step: a Ctrl-C anywhere in a multi-sequence step names what it
updated, whether it came before the first sequence, inside one or after the last."""

import pytest

from labkit.core.errors import Interrupted
from labkit.core.options import RunOptions

SEQS = ["00", "01", "02"]


def _interrupted_at(where: str) -> str:
    run = RunOptions(seqs=SEQS, progress=False)
    with pytest.raises(Interrupted) as e, run.sequence_step("unused") as each_sequence:
        if where == "before":
            raise KeyboardInterrupt

        def step(s):
            if where == s:
                raise KeyboardInterrupt
            return s

        assert each_sequence(step) == {s: s for s in SEQS}
        raise KeyboardInterrupt  # as the step writes its report
    return str(e.value)


@pytest.mark.parametrize("where, updated, old", [
    ("before", "none", "00, 01, 02"),
    ("00", "none", "00, 01, 02"),
    ("01", "00", "01, 02"),
    ("after", "00, 01, 02", "none"),
])
def test_an_interrupt_names_the_sequences_it_updated(where, updated, old):
    assert _interrupted_at(where) == (f"sequences updated: {updated}; not updated (old "
                                      f"outputs intact): {old}")


def test_a_step_that_finishes_returns_every_sequence():
    with RunOptions(seqs=SEQS).sequence_step("unused") as each_sequence:
        assert each_sequence(int) == {"00": 0, "01": 1, "02": 2}
