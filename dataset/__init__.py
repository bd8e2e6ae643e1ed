"""Datasets and collection: the on-disk format of fwm's data, the drivers that fill it
(transitions, evaluation and action-ranking sets), inspection, and atomic file IO.

Data flow: :mod:`sim` (physics, perception) → :mod:`dataset` (shards on disk) →
:mod:`training` (checkpoints) → :mod:`planning`.
"""
