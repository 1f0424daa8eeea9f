"""`ffbench.setpoint`, the public name of the setpoint module, which lives in `ffbench.plan.setpoint`.

This module replaces itself with that one: `ffbench.setpoint is ffbench.plan.setpoint`.
"""

import sys

from .plan import setpoint as _setpoint

sys.modules[__name__] = _setpoint
