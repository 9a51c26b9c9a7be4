"""The hardware edge: acquisition plans, devices, the journaled runner, the TCP emulator.

Modules: :mod:`~slicejax.runner.profile` (device mechanics, travel model),
:mod:`~slicejax.runner.plan` (plans, travel-optimised order, time estimate),
:mod:`~slicejax.runner.devices` (device protocol, simulated and TCP devices, URIs),
:mod:`~slicejax.runner.emulator` (the loopback TCP server), :mod:`~slicejax.runner.journal`
(crash-safe RUN.h5 journal), :mod:`~slicejax.runner.acquire` (the runner),
(commands: :mod:`slicejax.cli.acquire`). Nothing in the pure core imports this package.
"""
