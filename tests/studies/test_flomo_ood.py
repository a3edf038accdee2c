"""FLOMO Tables 1 / 5 study: model rows, the OOD data filter and the table aggregation."""

import torch

from wamlab import keys
from wamlab.models.flomo.config import VARIANTS, FlomoConfig
from wamlab.models.flomo.data import LatentWindows
from wamlab.studies import flomo_ood as O


def test_model_rows_are_config_variants_and_bc_is_action_only():
    for name, (variant, _human) in O.MODELS.items():
        assert variant in VARIANTS, name
    assert O.MODELS["BC"] == ("action_only", False)
    assert O.MODELS["FLOMO (no human video)"] == ("flomo", False) and O.MODELS["FLOMO"] == ("flomo", True)
    assert FlomoConfig.from_preset("test", variant="action_only").targets == ()


def test_robot_windows_keep_only_the_apple_and_all_human_ones():
    tasks = ["Put the apple in the bowl.", "Put the cup in the bowl.", "Put the cup in the bowl.",
             "Close the cabinet door."]
    emb = ["robot", "robot", "human", "human"]
    w = LatentWindows({"x": torch.arange(4)}, {keys.TASK: tasks, keys.EMBODIMENT: emb, keys.SOURCE: emb})
    assert O._robot_apple(w) == [0, 2, 3]
    # every OOD condition is seen only in human episodes of the full mixture
    human_tasks = {s.task for s in O.full_config().data.sources if s.embodiment == "human"}
    for cond, task, _obj in O.CONDITIONS:
        assert task in human_tasks, cond


def test_table_averages_ood_conditions_with_episodes():
    rows = [{"model": "FLOMO", "condition": "in-distribution", "SR": 1.0, "TP": 1.0, "episodes": 2},
            {"model": "FLOMO", "condition": "unseen object", "SR": 0.5, "TP": 0.75, "episodes": 2},
            {"model": "FLOMO", "condition": "unseen task", "SR": 0.0, "TP": 0.5, "episodes": 1},
            {"model": "FLOMO", "condition": "unseen motion primitive", "SR": None, "TP": None, "episodes": 0}]
    t = O.table(rows)["FLOMO"]
    assert t["OOD average SR"] == 0.25 and t["OOD average TP"] == 0.625
    assert t["in-distribution"]["SR"] == 1.0 and t["unseen motion primitive"]["SR"] is None
    assert O.table(rows[3:])["FLOMO"]["OOD average SR"] is None
