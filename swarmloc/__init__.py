"""swarmloc: decentralized cooperative localization of robot teams.

Layers, each importing only from those before it: ``protocol`` (ids, keys,
messages, schedule, Zenoh sessions), ``agent`` (the maths and one robot's
agent), ``simhub`` (the simulated world and its publisher), then
``swarmloc.eval`` (methods in one process, metrics, run folders),
``swarmloc.viz`` (Rerun), ``swarmloc.launch`` (the launcher) and
``swarmloc.cli``.
"""

__version__ = "0.1.0"
