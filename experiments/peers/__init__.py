"""Peer baselines for the throughput benchmark (``python -m experiments.bench peers``).

:mod:`experiments.peers.delay_wrapper` delays Gymnasium envs in plain Python
(numpy + gymnasium only, no JAX) with the delivery rules of
:class:`envs.delay.DelayWrapper`. Nothing is imported here, so importing this
package never needs the optional ``peers`` extra.
"""
