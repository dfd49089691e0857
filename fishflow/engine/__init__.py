"""The engine: flow files, parameters, the registry of tasks, cache keys, and running a plan of tasks."""
