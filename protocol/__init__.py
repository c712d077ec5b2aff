"""The contract between swarmloc processes: ids, messages and the schedule."""
