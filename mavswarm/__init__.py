"""mavswarm: swarms of micro aerial vehicles stabilised under visual relative localization.

From a script or a notebook (mavswarm.api; imported on first use, so that ``import mavswarm.wire`` and the
other layers never pull in the launcher):

    import mavswarm
    flight = mavswarm.run(mavswarm.load("exp4").changed({"rules.Lr": 2.5}), duration=20).flight()
"""

__version__ = "0.1.0"

API = ("Flight", "Run", "RunError", "Scenario", "ScenarioError", "load", "read", "run")
__all__ = ["__version__", *API]


def __getattr__(name: str):
    if name in API:
        from mavswarm import api

        return getattr(api, name)
    raise AttributeError(f"module 'mavswarm' has no attribute {name!r}")
