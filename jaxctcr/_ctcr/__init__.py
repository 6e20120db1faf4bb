"""CTCR: crossing curves, stability intervals, regions and delay margins."""
