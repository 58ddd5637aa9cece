"""The top layer: the ``labkit`` command (:mod:`.cli`) and ``make demo`` (:mod:`.demo`).
Handlers parse, call one step, print its report; the work is in the layers below."""
