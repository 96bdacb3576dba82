"""Thin entry points: collect tracking-error data (:mod:`train.collect`), train and calibrate a
risk model. ``train`` may import ``sim``, ``risk_models`` and ``torch_mppi``; nothing imports
``train``."""
