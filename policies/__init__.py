"""Control policies: TD3, CQL, hybrid FNO-TD3, and baselines."""
