"""The hardware edge: acquisition plans, devices, the journaled runner, the TCP emulator.

Modules: :mod:`~slicejax.runner.profile` (the travel model of a device profile),
:mod:`~slicejax.runner.plan` (travel-optimised order, time estimate, making a plan),
:mod:`~slicejax.runner.devices` (device protocol, simulated and TCP devices, URIs),
:mod:`~slicejax.runner.emulator` (the loopback TCP server), :mod:`~slicejax.runner.acquire`
(the runner); the files they read and write are in :mod:`slicejax.io` (``device_profile``,
``plan_file``, ``journal``: the crash-safe RUN.h5 journal); commands: :mod:`slicejax.cli.acquire`.
Nothing in the pure core imports this package.
"""
