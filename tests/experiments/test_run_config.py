"""Config validation, seeds and grid expansion (riskrl.experiments.config)."""

from __future__ import annotations

import numpy as np
import pytest

from riskrl.experiments.config import (
    ConfigError,
    cell_id,
    expand_grid,
    load_config,
    resolve_config,
)

BASE = {"algo": "icvar-rm", "env": "riskrl/TabularMDP-v0", "risk": "cvar:0.1", "episodes": 5}


@pytest.mark.parametrize("change, match", [
    ({"episode": 5}, r"unknown key 'episode'\. Did you mean 'episodes'\?"),
    ({"workers": 2}, r"unknown key 'workers' \(it is a command-line option"),
    ({"algo": "ra-ubc"}, r"key 'algo'.*Did you mean 'ra-ucb'\?"),
    ({"algo": ["ra-ucb", 3]}, r"key 'algo' must be an algorithm name"),
    ({"env": "riskrl/RobotNav-v0"}, r"key 'env'.*Did you mean 'riskrl/RobotNavigation-v0'"),
    ({"risk": "cvr:0.1"}, r"key 'risk'"),
    ({"risk": "cvar:1.5"}, r"key 'risk'.*alpha"),
    ({"episodes": -5}, r"key 'episodes' must be an int >= 1.*Got -5"),
    ({"episodes": 2.5}, r"key 'episodes' must be an int >= 1"),
    ({"episodes": True}, r"key 'episodes'"),
    ({"seed": [0, 0]}, r"key 'seed' lists a value twice"),
    ({"seed": -1}, r"key 'seed' must be an int in \[0, 2\*\*63\)"),
    ({"seed": 1, "n_seeds": 3}, r"either 'seed' or 'n_seeds'"),
    ({"n_seeds": 0}, r"key 'n_seeds'"),
    ({"eval_episodes": -1}, r"key 'eval_episodes'"),
    ({"save_agent": "yes"}, r"key 'save_agent' must be a bool"),
    ({"env_kwargs": [1]}, r"key 'env_kwargs' must be a table"),
    ({"algo_kwargs": {"pbop": {"delta": 0.1}}}, r"\[algo_kwargs.pbop\] names an algorithm"),
    # TOML has no null: config.toml could not be written
    ({"algo_kwargs": {"weight_bound": None}}, r"key 'algo_kwargs.weight_bound' is null"),
    ({"algo_kwargs": {"icvar-rm": {"delta": None}}}, r"key 'algo_kwargs.icvar-rm.delta' is null"),
    ({"env_kwargs": {"sizes": [3, None]}}, r"key 'env_kwargs.sizes\[1\]' is null"),
    ({"teacher_kwargs": {"temperature": None}}, r"key 'teacher_kwargs.temperature' is null"),
])
def test_bad_configs_name_the_key(change, match):
    with pytest.raises(ConfigError, match=match):
        resolve_config({**BASE, **change}, source="cfg.toml")


def test_missing_required_key_and_file(tmp_path):
    with pytest.raises(ConfigError, match="missing required key 'algo'"):
        resolve_config({"env": "riskrl/TabularMDP-v0"})
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("algo = [\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_defaults_and_dash_keys(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('algo = "icvar-rm"\nenv = "riskrl/TabularMDP-v0"\neval-episodes = 3\n'
                    '[env-kwargs]\nmodel = "risky_shortcut"\n')
    cfg = load_config(path)
    assert cfg["risk"] == ["cvar:0.1"] and cfg["episodes"] == [100] and cfg["seed"] == [0]
    assert cfg["eval_episodes"] == 3 and cfg["env_kwargs"] == {"model": "risky_shortcut"}
    assert resolve_config(cfg) == cfg  # resolving is idempotent (config.toml re-runs)


def test_n_seeds_spawned_from_root_seed():
    cfg = resolve_config({**BASE, "n_seeds": 4, "root_seed": 7})
    children = np.random.SeedSequence(7).spawn(4)
    assert cfg["seed"] == [int(c.generate_state(1, dtype=np.uint32)[0]) for c in children]
    assert len(set(cfg["seed"])) == 4
    assert resolve_config({**BASE, "n_seeds": 4, "root_seed": 7})["seed"] == cfg["seed"]
    assert resolve_config({**BASE, "n_seeds": 4, "root_seed": 8})["seed"] != cfg["seed"]


def test_grid_order_ids_and_algo_kwargs():
    cfg = resolve_config({**BASE, "algo": ["ra-ucb", "kovi"], "risk": ["cvar:0.1", "cvar:0.5"],
                          "seed": [0, 1, 2],
                          "algo_kwargs": {"beta": 0.5, "ra-ucb": {"n_samples": 7}}})
    cells = expand_grid(cfg)
    # KOVI is risk-neutral: one cell per seed (risk "mean"), not one per risk value
    assert len(cells) == 2 * 3 + 3
    assert [(c["risk"], c["seed"]) for c in cells if c["algo"] == "kovi"] == [
        ("mean", 0), ("mean", 1), ("mean", 2)]
    assert [c["index"] for c in cells] == list(range(9))
    assert [(c["algo"], c["risk"], c["seed"]) for c in cells[:4]] == [
        ("ra-ucb", "cvar:0.1", 0), ("ra-ucb", "cvar:0.1", 1), ("ra-ucb", "cvar:0.1", 2),
        ("ra-ucb", "cvar:0.5", 0)]
    assert cells[0]["algo_kwargs"] == {"beta": 0.5, "n_samples": 7}
    assert cells[-1]["algo_kwargs"] == {"beta": 0.5}
    assert cells[0]["grid_axes"] == ["algo", "risk", "seed"]
    ids = [c["cell_id"] for c in cells]
    assert len(set(ids)) == len(ids)
    assert ids == [c["cell_id"] for c in expand_grid(resolve_config(dict(cfg)))]
    changed = dict(cells[0], episodes=6)
    assert cell_id(changed) != cells[0]["cell_id"]
    # where a cell is stored (its index) does not change what it computes
    assert cell_id(dict(cells[0], index=99)) == cells[0]["cell_id"]



def test_equivalent_risk_strings_and_a_lone_root_seed_are_refused():
    """"cvar:0.1" and "CVaR:0.10" made two cells (two ids) of the same runs; root_seed without
    n_seeds was ignored in config files (the CLI refused it)."""
    from riskrl.experiments.config import ConfigError, resolve_config

    base = {"algo": "icvar-rm", "env": "riskrl/TabularMDP-v0"}
    with pytest.raises(ConfigError, match=r"same measure twice: 'cvar:0.1' and 'CVaR:0.10'"):
        resolve_config({**base, "risk": ["cvar:0.1", "CVaR:0.10"]})
    with pytest.raises(ConfigError, match=r"'root_seed' is the root of 'n_seeds'"):
        resolve_config({**base, "root_seed": 5})
    assert resolve_config({**base, "root_seed": 0})["seed"] == [0]  # (as config.toml holds it)
    assert len(resolve_config({**base, "risk": ["cvar:0.1", "cvar:0.2"]})["risk"]) == 2


@pytest.mark.parametrize("pair", [("mean", "cvar:1"), ("wang:0", "mean"), ("evar:1", "mean"),
                                  ("semidev:0", "mean"), ("meanvar:0", "cvar:1.0")])
def test_risks_of_the_same_function_are_refused(pair):
    """'mean' and 'cvar:1' are different objects of the same measure: they made two cells of
    identical runs (same returns, same regret)."""
    from riskrl.experiments.config import ConfigError, resolve_config

    base = {"algo": "pbop", "env": "riskrl/TabularMDP-v0"}
    with pytest.raises(ConfigError, match=rf"same measure twice: '{pair[0]}' and '{pair[1]}' "
                                          r"\(.+\) cannot be told apart \(they agree to 1e-13"):
        resolve_config({**base, "risk": list(pair)})


def test_close_but_different_risks_are_kept():
    """The probe tells apart measures that differ only on atoms of tiny weight (CVaR at
    alpha = 1e-12 is not the minimum where an atom weighs 1e-15) or by 1e-7 in alpha."""
    from riskrl.experiments.config import resolve_config

    risks = ["worst", "cvar:1e-12", "cvar:0.1", "cvar:0.1000001", "var:0.1", "cvar:0.999",
             "mean", "evar:0.1", "wang:0.5", "semidev:0.5", "power:0.5", "entropic:1",
             "meanvar:0.5"]
    assert resolve_config({"algo": "pbop", "env": "riskrl/TabularMDP-v0",
                           "risk": risks})["risk"] == risks


def test_seeds_must_fit_the_result_tables():
    """A seed of 2**63 passed validation and failed in the cell (int64 columns), leaving an
    empty run folder."""
    from riskrl.experiments.config import ConfigError, resolve_config

    base = {"algo": "icvar-rm", "env": "riskrl/TabularMDP-v0"}
    assert resolve_config({**base, "seed": 2 ** 63 - 1})["seed"] == [2 ** 63 - 1]
    with pytest.raises(ConfigError, match=r"key 'seed' must be an int in \[0, 2\*\*63\)"):
        resolve_config({**base, "seed": [0, 2 ** 63]})


def test_teacher_kwargs_are_part_of_the_cell_id():
    """Two runs differing only in the teacher's temperature compute different numbers."""
    base = {**BASE, "algo": "ra-pbrl"}
    cold = expand_grid(resolve_config({**base, "teacher_kwargs": {"temperature": 1.0}}))
    hot = expand_grid(resolve_config({**base, "teacher_kwargs": {"temperature": 5.0}}))
    assert len(cold) == len(hot) == 1
    assert cold[0]["teacher_kwargs"] == {"temperature": 1.0}
    assert hot[0]["teacher_kwargs"] == {"temperature": 5.0}
    assert cold[0]["cell_id"] != hot[0]["cell_id"]
    assert cell_id(dict(cold[0], teacher_kwargs={"temperature": 5.0})) == hot[0]["cell_id"]


def test_algorithm_kwargs_override_the_shared_ones():
    cfg = resolve_config({**BASE, "algo": ["ra-pbrl", "icvar-rm"],
                          "algo_kwargs": {"delta": 0.1, "ra-pbrl": {"delta": 0.2}}})
    by_algo = {c["algo"]: c["algo_kwargs"] for c in expand_grid(cfg)}
    assert by_algo == {"ra-pbrl": {"delta": 0.2}, "icvar-rm": {"delta": 0.1}}
