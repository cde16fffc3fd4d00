"""The smallest Avoiding run the tests train: a 16-wide net for 2 epochs on 24 scripted demonstrations."""

AVOIDING = {"model": {"width": 16, "depth": 1, "head_depth": 0, "n_steps": 2},
            "train": {"epochs": 2, "batch_size": 256, "checkpoint_every": 1},
            "data": {"source": "scripted", "n_demos": 24}}
