"""The commands of :mod:`hhpe.models`: ``hhpe-train`` (:mod:`.train`) and ``python -m
hhpe.models.peers`` (:mod:`.peers`). The library modules hold no argparse and no ``main``."""
