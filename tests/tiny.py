"""The smallest Avoiding run the tests train: a 16-wide net for 2 epochs on 24 scripted demonstrations."""

AVOIDING = {"model": {"width": 16, "depth": 1, "head_depth": 0, "n_steps": 2},
            "train": {"epochs": 2, "batch_size": 256, "checkpoint_every": 1},
            "data": {"source": "scripted", "n_demos": 24}}


def train_avoiding(root, methods=("slfm", "fm")) -> dict:
    """The tiny point-mass runs of `methods`, trained as `slfm train` trains them, under root/METHOD."""
    from slfm_cli.core.config import build
    from slfm_cli.core.train import train
    from tasks.registry import get_task

    task = get_task("avoiding")
    for method in methods:
        cfg = task.resolve(build("avoiding", method, 0, task.defaults(), overrides=AVOIDING), None)
        train(cfg, task.dataset(cfg, None), root / method, progress=False)
    return {m: root / m for m in methods}


def avoiding_intervene(ck, where, out, tag, decision: str = "band", depths=(), progress: bool = False, **cfg):
    """`protocols.intervene.intervene` on Avoiding as `slfm intervene` runs it: the protocol of `decision` and
    `depths` (its rule family's entropy threshold unless `cfg` gives one) on `where`, a physics or an Evaluation."""
    from protocols.intervene import InterveneConfig, intervene
    from slfm_cli.core.task_contract import Evaluation
    from tasks.avoiding_task import AvoidingTask

    task = AvoidingTask()
    protocol = task.protocol({"decision": decision, "depths": ",".join(f"{y:g}" for y in depths) or None})
    evaluation = where if isinstance(where, Evaluation) else task.on_physics(where)
    config = InterveneConfig(**{"entropy_threshold": protocol.entropy_threshold, **cfg,
                                "task_options": protocol.options})
    return intervene(ck, task, config, protocol, evaluation, out, tag, progress=progress)
