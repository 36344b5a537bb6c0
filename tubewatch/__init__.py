"""TubeWatch core: point clouds of a hyperloop tube in, typed change results out.

The core is pure: it takes numpy arrays and frozen parameter models and returns result
dataclasses. It imports no web framework, database, task queue or viewer (a test checks it).
File formats live in :mod:`tubewatch.io`, the only place in the core that touches files.
"""

__version__ = "0.1.0"
