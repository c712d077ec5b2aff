"""The launcher of a distributed run: topology, child processes, the collector and the run folder."""
