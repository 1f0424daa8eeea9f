"""ffbench: a MuJoCo physics testbench for feedforward motion control."""

from .errors import InputError
from .runner import Result, from_dict, load, run
from .scenario import Scenario
from .trace import Trace

__all__ = ["InputError", "Result", "Scenario", "Trace", "from_dict", "load", "run"]
