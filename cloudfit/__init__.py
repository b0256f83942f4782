"""cloudfit: fitting, data generation and the command line around the differentiable forward model
in ``forward`` (Nishita, Dobashi & Nakamae 1996)."""

__version__ = "0.1.0"
