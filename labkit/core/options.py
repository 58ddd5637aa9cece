"""What every dataset step takes besides its own settings, and what every step returns.

A step is called as ``step(dataset, options=StepOptions(...), run=RunOptions(...))`` (both
keyword-only) and returns a :class:`StepReport`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from labkit.core.fileio import write_json

DEFAULT_CAD = "jason1.obj"


@dataclass(frozen=True)
class RunOptions:
    """How a step runs, not what it computes.  seqs: the sequences to process (None: every
    sequence of the dataset); workers: processes (None: every core it may use); progress:
    progress bars on stderr."""

    seqs: list[str] | None = None
    workers: int | None = None
    progress: bool = True

    def sequences(self, dataset: str | Path) -> list[str]:
        from labkit.core.dataset import sequences

        return list(self.seqs) if self.seqs else sequences(dataset)

    @contextmanager
    def sequence_step(self, dataset: str | Path) -> Iterator[Callable[[Callable], dict]]:
        """The body of a step that writes sequence by sequence; yields ``each_sequence(step)
        -> {sequence: step(sequence)}`` over the sequences in order.  A Ctrl-C anywhere in
        the body (while the step prepares, inside a sequence, or as it writes its report)
        raises :class:`Interrupted` saying which sequences were updated and which were not."""
        from labkit.core.errors import Interrupted

        seqs, done = self.sequences(dataset), {}

        def each_sequence(step: Callable) -> dict:
            for s in seqs:
                done[s] = step(s)
            return dict(done)

        try:
            yield each_sequence
        except KeyboardInterrupt:
            raise Interrupted.after(list(done), seqs) from None


@dataclass(frozen=True)
class CadSpec:
    """The target's CAD model: an OBJ path (keypoints.json and markers.json beside it are
    read too) or a shipped model's name, and the unit of its coordinates (m, cm, mm; None:
    metres for a path given, lab.yaml's ``cad_units`` for the dataset's own model).
    path None: the dataset's own model (lab.yaml's ``cad``, else ``cad/jason1.obj``)."""

    path: str | Path | None = None
    units: str | None = None

    def resolve(self, dataset: str | Path) -> CadSpec:
        """This spec with the dataset's model (and its units) filled in where no path was
        given; a unit given explicitly wins over lab.yaml's."""
        if self.path is not None:
            return CadSpec(self.path, self.units or "m")
        from labkit.core.dataset import read_lab

        lab = read_lab(dataset)
        return CadSpec(Path(dataset) / lab.cad, self.units or lab.cad_units)

    def resolve_or_shipped(self, dataset: str | Path) -> CadSpec:
        """As :meth:`resolve`, falling back to the shipped Jason-1 when the dataset has no
        model file (a simulated dataset's truth is enough for training); a path given is
        kept (:meth:`load` refuses it, naming it, if it is not a model)."""
        spec = self.resolve(dataset)
        if self.path is not None or Path(spec.path).is_file():
            return spec
        return CadSpec(DEFAULT_CAD, self.units or "m")

    def load(self):
        """The :class:`labkit.core.cad.CadModel` (path None: the shipped Jason-1)."""
        from labkit.core.cad import load_cad

        return load_cad(self.path if self.path is not None else DEFAULT_CAD,
                        self.units or "m")


class StepReport(Mapping):
    """A step's result, the way evo's ``Result`` carries its statistics: the content is the
    strict-JSON report the step writes (``to_json()``, also readable as a read-only
    mapping), and ``summary()`` (or ``str()``) gives the lines a person reads.  dataset: the
    folder the step worked on (for the paths in the summary)."""

    def __init__(self, content: dict, dataset: Path | None = None):
        self.content = content
        self.dataset = None if dataset is None else Path(dataset)

    def to_json(self) -> dict:
        return self.content

    def write(self, path: str | Path) -> None:
        """The content as strict JSON, atomically."""
        write_json(path, self.content)

    def summary(self) -> str:
        return "\n".join(f"{k}: {v}" for k, v in self.content.items())

    def __str__(self) -> str:
        return self.summary()

    def __getitem__(self, key):
        return self.content[key]

    def __iter__(self) -> Iterator:
        return iter(self.content)

    def __len__(self) -> int:
        return len(self.content)
