"""fit_batch and ``sfs-jax fit-batch``: each member's fit equals its own fit, the captures of one
shape share one compiled solve per stage, other shapes form their own groups; the stacking
of problems and the memory chunks."""

import csv

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from sfs_jax.apps.cli import main
from sfs_jax.config import config_from_dict
from sfs_jax.fitting import fit_scene
from sfs_jax.fitting.batch import batch_summary, fit_batch, fitted_alone
from sfs_jax.fitting.groups import memory_chunks
from sfs_jax.fitting.members import NotStackable, num_member_compiled, stack_trees, unstack_tree
from sfs_jax.memory import BASE_BYTES
from sfs_jax.solvers import num_compiled
from sfs_jax.synthetic import make_scene


def _cfg(dtype="float64"):
    return config_from_dict({"data": {"size": 24}, "fit": {"max_steps": 30, "dtype": dtype}, "loss": {"data": "l2"}})


@pytest.fixture(scope="module")
def fits():
    """Two 24² heightfields (other albedos and noise) and a 20² one: their own fits, then the
    batch, with the compiled programs each added.  In float64: a float32 fit of the second
    moves its depth by 1.2e-4 when its images change by 2e-7 (one rounding), and a batch's
    vectorised sums round differently (8e-5 there; 2e-7 for the others)."""
    scenes = [
        make_scene(scene="heightfield", size=24, num_lights=6, albedo="blobs", seed=s, noise=0.01) for s in (0, 1)
    ]
    scenes.append(make_scene(scene="heightfield", size=20, num_lights=6, albedo="blobs", seed=2, noise=0.01))
    cfg = _cfg()
    lines = []
    with jax.enable_x64(True):
        singles = [fit_scene(s, cfg, log=None) for s in scenes]
        solves, batched = num_compiled(), num_member_compiled()
        results = fit_batch(scenes, cfg, log=lines.append)
    return {
        "singles": singles,
        "results": results,
        "solves_added": num_compiled() - solves,
        "batched_added": num_member_compiled() - batched,
        "lines": lines,
    }


@pytest.mark.slow
def test_each_member_equals_its_own_fit(fits):
    for i, (one, member) in enumerate(zip(fits["singles"], fits["results"])):
        rel = np.max(np.abs(member.depth - one.depth) / np.abs(one.depth))
        assert rel <= 1e-5, f"member {i}: max relative depth difference {rel:.3g}"
        assert [s.steps for s in member.stages] == [s.steps for s in one.stages]
        assert member.metrics["depth_rel_rmse"] == pytest.approx(one.metrics["depth_rel_rmse"], rel=1e-3)


@pytest.mark.slow
def test_one_shape_is_one_group_with_one_compiled_solve_per_stage(fits):
    groups = [r.init["batch"] for r in fits["results"]]
    assert groups[0] == groups[1] == {"group": 0, "members": 2}
    assert groups[2] == {"group": 1, "members": 1}
    # the two 24² captures: one vmapped program for their one stage (l2); the 20² one runs the
    # program its own fit compiled, as do every member's working-distance trials
    assert fits["batched_added"] == 1
    assert fits["solves_added"] == 0
    assert any("2 group(s)" in line for line in fits["lines"])


@pytest.mark.slow
def test_the_summary_has_a_row_per_member(fits):
    rows = batch_summary(["a", "b", "c"], fits["results"])
    assert [r["name"] for r in rows] == ["a", "b", "c"]
    assert [r["group_size"] for r in rows] == [2, 2, 1]
    assert rows[2]["shape"] == "20x20"
    assert all(r["mean_angular_error_deg"] < 5 for r in rows)


def test_stacked_trees_unstack_to_the_members():
    a = {"x": jnp.arange(6.0).reshape(2, 3), "n": 3, "c": 1.5}
    b = {"x": jnp.ones((2, 3)), "n": 3, "c": 2.5}
    s = stack_trees([a, b], np.float32)
    assert s["x"].shape == (2, 2, 3) and s["n"] == 3
    assert s["c"].dtype == np.float32 and list(np.asarray(s["c"])) == [1.5, 2.5]  # differing numbers stacked
    back = unstack_tree(s, 2)
    np.testing.assert_array_equal(np.asarray(back[1]["x"]), np.ones((2, 3)))
    with pytest.raises(NotStackable):
        stack_trees([a, {**b, "x": jnp.ones((3, 3))}], np.float32)
    with pytest.raises(NotStackable):
        stack_trees([a, {"x": a["x"], "n": 3}], np.float32)


def test_memory_chunks_keep_each_chunk_within_the_memory():
    gib = 2.0**30
    needs = [BASE_BYTES + 3 * gib] * 5
    chunks = memory_chunks(needs, available=(BASE_BYTES + 7 * gib) / 0.9)
    assert chunks == [[0, 1], [2, 3], [4]]
    assert memory_chunks(needs, available=1.0) == [[0], [1], [2], [3], [4]]  # one member a chunk at least
    assert memory_chunks(needs, available=1e15) == [[0, 1, 2, 3, 4]]


def _write_config(path, seed):
    raw = {
        "data": {"format": "synthetic", "scene": "heightfield", "size": 16, "num_lights": 4, "seed": seed},
        "fit": {"max_steps": 4, "multigrid": 0, "baseline_iterations": 1},
        "loss": {"data": "l2"},
    }
    path.write_text(yaml.safe_dump(raw))
    return str(path)


@pytest.mark.slow
def test_fit_batch_command_writes_a_folder_per_config_and_a_summary(tmp_path, capsys):
    a, b = _write_config(tmp_path / "first.yaml", 0), _write_config(tmp_path / "second.yaml", 1)
    out = tmp_path / "out"
    assert main(["fit-batch", a, b, "--out", str(out)]) == 0
    for name in ("first", "second"):
        assert (out / name / "report.json").is_file() and (out / name / "depth.npy").is_file()
    rows = list(csv.DictReader(open(out / "summary.csv")))
    assert [r["name"] for r in rows] == ["first", "second"] and {r["group_size"] for r in rows} == {"2"}
    assert "| name |" in (out / "summary.md").read_text()
    assert main(["fit-batch", a, b, "--out", str(out)]) == 2  # exists: refused, as fit does
    assert "exists" in capsys.readouterr().err


def test_fit_batch_command_refuses_two_configs_of_one_name(tmp_path, capsys):
    (tmp_path / "x").mkdir()
    a, b = _write_config(tmp_path / "c.yaml", 0), _write_config(tmp_path / "x" / "c.yaml", 1)
    assert main(["fit-batch", a, b, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "named c twice" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_members_whose_fit_is_more_than_stages_are_fitted_alone():
    """The model ladder, the interreflection rounds and tiles run fits of their own: such a
    member is fitted by fit_scene, not with its group (the batch would skip their steps)."""
    sc = make_scene("sphere", size=16, num_lights=4)
    cfg = lambda **model_fit: config_from_dict({"data": {"size": 16}, **model_fit})  # noqa: E731
    assert fitted_alone(sc, cfg()) is None
    assert "model auto" in fitted_alone(sc, cfg(model={"light": "auto"}))
    assert "interreflection" in fitted_alone(sc, cfg(model={"interreflection": "one_bounce"}))
    assert "fit.tiles" in fitted_alone(sc, cfg(fit={"tiles": 2}))
