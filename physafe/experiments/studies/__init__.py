"""Studies: multi-plant, multi-controller measurements that regenerate a results table."""
