"""Set-up for the whole test session."""

import signal

# A suite started in the background of a non-interactive shell (`pytest &`, nohup) inherits SIGINT ignored, and so
# would every ffbench process the tests start: the Ctrl-C tests (test_faults, test_interrupts) would then send a
# signal nobody receives. Ctrl-C is Python's again here, so the processes the tests start get it at its default.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)
