"""torchmap.pipeline.interrupt: a SIGINT swallowed by Python still stops the fit at its next callback."""

import os
import signal

import pytest

from torchmap.pipeline import interrupt


def test_a_swallowed_sigint_is_raised_again_by_check():
    with interrupt.sigint_guard():
        interrupt.check()  # nothing requested yet
        try:
            os.kill(os.getpid(), signal.SIGINT)  # delivered to this (main) thread's handler
            for _ in range(1000):  # bytecode boundaries: the handler runs at one of them
                pass
        except KeyboardInterrupt:
            pass  # "swallowed", as Python does when it lands in a destructor
        assert interrupt.requested()
        with pytest.raises(KeyboardInterrupt):
            interrupt.check()
    assert not interrupt.requested()  # reset on leaving, the previous handler back
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
