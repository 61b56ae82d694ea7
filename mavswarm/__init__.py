"""mavswarm: swarms of micro aerial vehicles stabilised under visual relative localization."""

__version__ = "0.1.0"
