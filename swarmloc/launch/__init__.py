"""The launcher of a distributed run: topology, child processes, the collector and the run folder."""

# What `swarmloc swarm --rerun` may ask of the viewer.
RERUN_MODES = ("none", "save", "serve", "connect")
