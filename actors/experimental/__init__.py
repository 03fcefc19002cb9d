"""The actors' side of the experimental options (see embrl/experimental/__init__.py)."""
