"""The library core: configs, random streams, networks, the flow policies, training, checkpoints and
result tables. It imports nothing from tasks/, protocols/, the reports or the command line."""
