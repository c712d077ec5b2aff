"""The contract between swarmloc processes: ids, keys, messages, the stationary schedule, and Zenoh sessions."""
