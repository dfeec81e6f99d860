"""Presets: the built-ins load, `paper` is Table 1, and malformed files say what is wrong."""

import pytest

from core.errors import UserError
from core.schedule import BUILTIN_DIR as BUILTIN
from core.schedule import (
    apply_overrides,
    list_presets,
    load_preset,
    scaled_schedule,
    schedule_to_dict,
)

TABLE_1 = [  # steps, layers, fade-in (residual), epsilon, lambda
    (200, 5, False, 0.025, 0.0), (200, 6, True, 0.01, 0.1), (200, 6, False, 0.01, 0.1),
    (200, 7, True, 0.0025, 0.2), (200, 7, False, 0.0025, 0.2), (200, 8, True, 0.0, 0.5),
    (800, 8, False, 0.0, 0.5),
]


def stages(schedule):
    return [(s.steps, s.layers, s.fade_in, s.epsilon, s.lam) for s in schedule.stages]


def test_builtins_all_load():
    names = {p["name"] for p in list_presets() if p["builtin"]}
    assert {"paper", "deepsdf", "sur", "sur_wo", "sam", "preview"} <= names
    for name in names:
        assert load_preset(name).total_steps > 0


def test_paper_is_table_1():
    paper = load_preset("paper")
    assert stages(paper) == TABLE_1
    assert (paper.network.width, paper.network.depth, paper.network.skip_layer) == (512, 8, 4)
    assert paper.network.dropout == 0.2 and paper.network.weight_norm
    assert paper.training.batch == 16384 and paper.training.delta == 0.1
    assert (paper.training.hard, paper.training.semi_hard, paper.training.easy) == (
        "up", "up", "down")
    assert paper.sampling.points == 500_000


def test_baseline_and_ablations():
    base = load_preset("deepsdf")
    assert base.total_steps == 2000
    assert all(s.layers == 8 and s.epsilon == 0 and s.lam == 0 for s in base.stages)
    sur = load_preset("sur")
    assert [s[:3] + (s[3],) for s in stages(sur)] == [t[:4] for t in TABLE_1]
    assert all(s.lam == 0 for s in sur.stages)
    assert all(s.layers == 8 for s in load_preset("sur_wo").stages)
    sam = load_preset("sam")
    assert [s.lam for s in sam.stages] == [t[4] for t in TABLE_1]
    assert all(s.epsilon == 0 for s in sam.stages)


def test_preview_is_coarse_to_fine():
    preview = load_preset("preview")
    assert len(preview.stages) >= 4
    eps = [s.epsilon for s in preview.stages]
    assert eps == sorted(eps, reverse=True) and eps[-1] == 0


def test_partial_file_takes_defaults(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text("[training]\nbatch = 1024\n[[stages]]\nsteps = 3\nlayers = 8\n")
    s = load_preset(path)
    assert s.name == "mine" and s.training.batch == 1024
    assert s.training.lr == 5e-4 and s.network.width == 512
    assert s.stages[0].epsilon == 0.0 and not s.stages[0].fade_in


def test_resolved_dict_round_trip():
    data = schedule_to_dict(load_preset("paper"))
    assert [set(st) for st in data["stages"]] == [
        {"steps", "layers", "fade_in", "epsilon", "lambda"}] * 7


@pytest.mark.parametrize("body, message", [
    ("[[stages]]\nsteps = 10\nlayers = 8\nepsilon = -0.1\n", "stage 1: epsilon: must be >= 0"),
    ("[[stages]]\nsteps = 10\nlayers = 8\nlambda = 1.0\n", "stage 1: lambda: must be in [0, 1)"),
    ("[[stages]]\nsteps = 10\nlayers = 8\n[[stages]]\nsteps = 10\nlayers = 7\n",
     "stage 2: layers: the network cannot shrink"),
    ("[[stages]]\nsteps = 10\nlayers = 6\nfade_in = true\n", "stage 1: fade_in"),
    ("[[stages]]\nsteps = 10\nlayers = 6\n[[stages]]\nsteps = 10\nlayers = 6\nfade_in = true\n",
     "stage 2: fade_in: a fade-in needs exactly one new layer"),
    ("[[stages]]\nsteps = 0\nlayers = 8\n", "stage 1: steps: must be 1..10000000"),
    ("[[stages]]\nsteps = 9223372036854775807\nlayers = 8\n", "stage 1: steps: must be 1.."),
    ("[[stages]]\nsteps = 10\nlayers = 8\nepslion = 0.1\n", "stage 1: unknown key 'epslion'"),
    ("[[stages]]\nsteps = 10\nlayers = 9\n", "stage 1: layers: must be 1..8"),
    ("[[stages]]\nsteps = 10\nlayers = 3\n", "stage 1: layers: must be above [network] skip"),
    ("[[stages]]\nsteps = 10\n", "stage 1: missing 'layers'"),
    ("[[stages]]\nsteps = 'ten'\nlayers = 8\n", "stage 1: steps: must be a whole number"),
    ("[training]\nbatch = true\n[[stages]]\nsteps = 1\nlayers = 8\n",
     "[training] batch: must be a whole number (got true)"),
    ("[network]\nwidht = 3\n[[stages]]\nsteps = 1\nlayers = 8\n", "[network]: unknown key 'widht'"),
    ("[training]\nbatch = 0\n[[stages]]\nsteps = 1\nlayers = 8\n", "[training] batch: must be"),
    ("[training]\neasy = 'sideways'\n[[stages]]\nsteps = 1\nlayers = 8\n", "[training] easy"),
    # The output is a tanh: under a delta of 5, an epsilon of 2 exceeds every error it makes.
    ("[training]\ndelta = 5\n[[stages]]\nsteps = 1\nlayers = 8\nepsilon = 2\n",
     "[training] delta: must be in (0, 1], the network's output being a tanh (got 5)"),
    ("[network]\nwidth = 64\nlatent_size = 61\n[[stages]]\nsteps = 1\nlayers = 8\n",
     "[network] width: must be larger than 3 + latent_size = 64 with a skip layer, which "
     "concatenates the input (got 64)"),
    ("[sampling]\nnear_std = [0.1, -1]\n[[stages]]\nsteps = 1\nlayers = 8\n",
     "[sampling] near_std"),
    # Shown as the TOML list it was given, not a Python tuple.
    ("[sampling]\nnear_std = []\n[[stages]]\nsteps = 1\nlayers = 8\n",
     "[sampling] near_std: must be 1+ numbers in (0, 1] (got [])"),
    ("stages = []\n", "needs at least one [[stages]]"),
    ("[[stages]\n", "not valid TOML"),
    ("colour = 'red'\n[[stages]]\nsteps = 1\nlayers = 8\n", "unknown key 'colour'"),
])
def test_malformed_presets_name_file_stage_and_field(tmp_path, body, message):
    path = tmp_path / "bad.toml"
    path.write_text(body)
    with pytest.raises(UserError) as err:
        load_preset(path)
    assert str(path) in str(err.value)
    assert message in str(err.value)


def test_without_a_skip_layer_the_latent_code_may_be_as_wide_as_the_network(tmp_path):
    path = tmp_path / "wide_code.toml"
    path.write_text("[network]\nwidth = 64\nlatent_size = 61\nskip_layer = 0\n"
                    "[[stages]]\nsteps = 1\nlayers = 8\n")
    assert load_preset(path).network.latent_size == 61


def test_unknown_preset_name_lists_choices():
    with pytest.raises(UserError, match="unknown preset 'papr'.*paper"):
        load_preset("papr")


def test_a_user_preset_named_like_a_built_in_cannot_replace_it(tmp_path):
    five_steps = "[[stages]]\nsteps = 5\nlayers = 8\n"
    (tmp_path / "paper.toml").write_text(five_steps)
    (tmp_path / "mine.toml").write_text(five_steps)
    assert load_preset("paper", tmp_path).total_steps == 2000
    assert load_preset("mine", tmp_path).total_steps == 5
    listed = {(p["name"], p["builtin"]): p["description"] for p in list_presets(tmp_path)}
    assert listed[("paper", False)].startswith("(ignored: a built-in preset has this name")
    assert not listed[("mine", False)].startswith("(ignored")


def test_a_preset_is_named_by_its_file_not_by_the_name_inside(tmp_path):
    # A copy of paper.toml, edited but still saying name = "paper", as users make them.
    copy = (BUILTIN / "paper.toml").read_text().replace("steps = 800", "steps = 80")
    assert 'name = "paper"' in copy
    (tmp_path / "mine.toml").write_text(copy)
    assert load_preset("mine", tmp_path).name == "mine"
    assert load_preset(tmp_path / "mine.toml").name == "mine"
    assert schedule_to_dict(load_preset("mine", tmp_path))["name"] == "mine"


def test_a_toml_file_is_a_file_whatever_the_case_of_its_suffix(tmp_path, monkeypatch):
    (tmp_path / "Mine.TOML").write_text("[[stages]]\nsteps = 7\nlayers = 8\n")
    monkeypatch.chdir(tmp_path)  # a bare file name, as typed in the folder that holds it
    assert load_preset("Mine.TOML").total_steps == 7


def test_a_folder_named_like_a_preset_is_not_listed(tmp_path):
    (tmp_path / "folder.toml").mkdir()
    (tmp_path / "paper.toml").write_text("[[stages]]\nsteps = 5\nlayers = 8\n")
    assert "folder" not in {p["name"] for p in list_presets(tmp_path)}
    with pytest.raises(UserError) as err:
        load_preset("papr", tmp_path)
    listed = str(err.value).split("available: ")[1]
    assert listed.count("paper") == 1  # the ignored user file is not offered


def test_an_override_sets_one_stage_by_its_number():
    from core.schedule import apply_overrides

    paper = load_preset("paper")
    changed = apply_overrides(paper, ["stages.2.lambda=0.3", "stages.epsilon=0.01"])
    assert [s.lam for s in changed.stages] == [
        0.3 if k == 1 else s.lam for k, s in enumerate(paper.stages)]
    assert {s.epsilon for s in changed.stages} == {0.01}
    with pytest.raises(UserError, match="name the setting too, e.g. stages.2.lambda=0.3"):
        apply_overrides(paper, ["stages.2=3"])
    for number in ("0", "8", "x"):
        with pytest.raises(UserError, match=f"no stage '{number}' \\(the preset has stages 1 to 7"):
            apply_overrides(paper, [f"stages.{number}.lambda=0.1"])


def test_longer_fits_stretch_the_learning_rate_decay_shorter_ones_keep_it():
    from core.schedule import apply_overrides

    paper = load_preset("paper")
    quarter = apply_overrides(paper, [], scale_steps=0.25)
    assert [s.steps for s in quarter.stages] == [round(s.steps / 4) for s in paper.stages]
    # A short fit keeps the preset's period: it has not converged yet, so decaying early
    # hurts it (measured: the README's evaluation).
    assert quarter.training.lr_decay_every == paper.training.lr_decay_every
    # Unstretched, a 4x fit would halve the rate 16 times.
    longer = apply_overrides(paper, [], scale_steps=4)
    assert longer.training.lr_decay_every == 4 * paper.training.lr_decay_every
    assert [s.steps for s in longer.stages] == [4 * s.steps for s in paper.stages]


def test_a_whole_number_may_be_written_as_toml_writes_floats():
    from core.schedule import apply_overrides

    preview = load_preset("preview")
    assert apply_overrides(preview, ["network.width=1e2"]).network.width == 100
    assert apply_overrides(preview, ["extraction.resolution=96.0"]).extraction.resolution == 96
    with pytest.raises(UserError, match=r"width: must be a whole number \(got 1.5\)"):
        apply_overrides(preview, ["network.width=1.5"])
    with pytest.raises(UserError, match=r"steps: must be 1..10000000 \(got 1000000000000\)"):
        apply_overrides(preview, ["stages.steps=1e12"])


def test_a_scaling_that_cuts_a_stage_under_ten_steps_is_warned_of():
    preview = load_preset("preview")  # 100, 130, 170, 200 steps

    def warning(scale, schedule=preview):
        return scaled_schedule(schedule, [], scale, "--scale-steps")[1]

    assert warning(1e-9) == (
        "--scale-steps 1e-09 leaves 4 of 4 stages with under 10 steps (stage 1: 1 of 100, "
        "stage 2: 1 of 130, stage 3: 1 of 170, stage 4: 1 of 200), too few to train; "
        "--scale-steps 0.1 or more avoids it")
    assert warning(0.08) == ("--scale-steps 0.08 leaves 1 of 4 stages with under 10 steps "
                             "(stage 1: 8 of 100), too few to train; --scale-steps 0.1 or more "
                             "avoids it")
    # What the advice says is enough is.
    assert warning(0.1) is None and warning(0.5) is None and warning(2.0) is None
    # A stage the preset itself makes short is the preset's choice, until scaling cuts it.
    short_first = apply_overrides(preview, ["stages.1.steps=4"])
    assert warning(0.5, short_first) is not None and warning(1.0, short_first) is None
    assert warning(0.1, short_first).endswith("stage 1: 1 of 4), too few to train; "
                                              "--scale-steps 1 or more avoids it")


def test_steps_past_the_limit_are_judged_only_once_scaled():
    preview = load_preset("preview")
    # 15M steps is past MAX_STEPS, but a half of it trains 7.5M, within it.
    halved, warning = scaled_schedule(preview, ["stages.steps=15000000"], 0.5, "--scale-steps")
    assert [s.steps for s in halved.stages] == [7_500_000] * 4 and warning is None
    _, warning = scaled_schedule(preview, ["stages.steps=20000000"], 1e-9, "--scale-steps")
    assert warning.startswith("--scale-steps 1e-09 leaves 4 of 4 stages with under 10 steps "
                              "(stage 1: 1 of 20000000, ")
    with pytest.raises(UserError, match=r"steps: must be 1..10000000 \(got 15000000\)"):
        scaled_schedule(preview, ["stages.steps=15000000"], 1.0, "--scale-steps")
    # A stage of no steps is a mistake at every scale: before, any but 1 made it one step.
    for scale in (1.0, 0.05, 3.0):
        with pytest.raises(UserError, match=r"stage 2: steps: must be 1..10000000 \(got 0\)"):
            scaled_schedule(preview, ["stages.2.steps=0"], scale, "--scale-steps")
    # A stage too long once scaled is the scale's doing too, and named as such.
    with pytest.raises(UserError, match=r"preview.toml \(\+ overrides, steps × 50\): stage 1: "
                                        r"steps: must be 1..10000000 \(got 450000000\)"):
        scaled_schedule(preview, ["stages.steps=9000000"], 50.0, "--scale-steps")
    # A steps value that is no number is refused by name, not multiplied.
    with pytest.raises(UserError, match=r"stage 1: steps: must be a whole number \(got 'abc'\)"):
        scaled_schedule(preview, ["stages.steps=abc"], 0.5, "--scale-steps")
    with pytest.raises(UserError, match=r"lr_decay_every: must be a whole number"):
        scaled_schedule(preview, ["training.lr_decay_every=abc"], 2.0, "--scale-steps")
