"""labkit: turn a visible-thermal motion-capture laboratory capture into a pose dataset.

The package is layered; a module imports only from its own layer or those below it:

* ``labkit.core``: geometry conventions, cameras, CAD models, the dataset layout, file I/O;
* ``labkit.render``: the headless renderer;
* ``calib`` (its own package): visible-thermal calibration;
* ``labkit.mocap``: Motive exports, pose-track math, ``labkit ingest``; ``labkit.capture``:
  ``labkit import`` and ``labkit validate``, a real lab's files into the layout;
* ``labkit.sim``: the simulated laboratory, ``labkit synth`` and ``labkit score``;
* ``labkit.imaging``: ``labkit align``, ``labkit mask`` and pose refinement;
* ``chinet`` and ``eval`` (their own packages): the network and its evaluation;
* ``labkit.apps``: the ``labkit`` command and ``make demo``.
"""

from labkit.core.errors import LabError

__all__ = ["LabError"]
__version__ = "0.1.0"
