"""Peer baselines for the throughput benchmark (``python -m experiments.bench peers``).

:mod:`dadac_envs.gymnasium_delay` (the library's) delays their Gymnasium envs
in plain Python with the delivery rules of :class:`envs.delay.DelayWrapper`.
Nothing is imported here, so importing this package never needs the optional
``peers`` extra.
"""
