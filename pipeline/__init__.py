"""The run: config, the Ray Data plan, resume, atomic shard writing, the run summary. Only here is Ray."""
