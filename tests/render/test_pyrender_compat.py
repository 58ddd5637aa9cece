"""labkit.render._pyrender_compat: the pyrender/PyOpenGL quirks it works around."""

import ctypes

import pytest

from labkit.render._pyrender_compat import interrupt_passes_through


def _gl_call_with(fault):
    """A GL call whose argument conversion raises ``fault``, wrapped by ctypes as it does."""
    class Arg:
        @classmethod
        def from_param(cls, _):
            raise fault

    fn = ctypes.CFUNCTYPE(None, Arg)(lambda _: None)
    return lambda: fn(0)


def test_a_ctrl_c_inside_a_gl_call_is_a_keyboard_interrupt():
    call = _gl_call_with(KeyboardInterrupt())
    with pytest.raises(ctypes.ArgumentError, match="KeyboardInterrupt"):
        call()  # what ctypes does on its own
    with pytest.raises(KeyboardInterrupt):
        interrupt_passes_through(call)()


def test_other_argument_errors_stay_what_they_are():
    with pytest.raises(ctypes.ArgumentError, match="ValueError"):
        interrupt_passes_through(_gl_call_with(ValueError("bad")))()
