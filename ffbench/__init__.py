"""ffbench: a MuJoCo physics testbench for feedforward motion control."""

from __future__ import annotations

from importlib import import_module

#: Public name -> the module that defines it (the subpackages follow the data: scenario -> plant -> plan ->
#: sim -> results -> analysis -> sweeps -> outputs -> cli). Imported on first use (PEP 562), so that
#: `import ffbench.cli` does not load MuJoCo before a command needs it.
_PUBLIC = {
    "InputError": "errors",
    "UserCodeError": "sim.usercode",
    "Result": "sim.runner",
    "Prepared": "sim.runner",
    "from_dict": "sim.runner",
    "load": "sim.runner",
    "prepare": "sim.runner",
    "run": "sim.runner",
    "check": "api",
    "modes": "api",
    "tune": "api",
    "learn": "api",
    "sweep": "api",
    "record": "api",
    "plot": "api",
    "frf": "api",
    "shaper_selection": "api",
    "Scenario": "scenario",
    "Trace": "results.trace",
    "Controller": "protocols",
    "Reading": "protocols",
    "RunInfo": "protocols",
}
__all__ = sorted(_PUBLIC) + ["__version__"]


def _version() -> str:
    """The installed version (read on first use: importlib.metadata costs a recording's writer process 30 ms at its start)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("ffbench")
    except PackageNotFoundError:  # a source tree that is not installed
        return "0+unknown"


def __getattr__(name: str):
    if name == "__version__":
        globals()[name] = value = _version()
        return value
    if name in _PUBLIC:
        value = getattr(import_module(f".{_PUBLIC[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'ffbench' has no attribute {name!r}")


def __dir__() -> list[str]:
    return __all__
