"""Config loading: the shipped files load; each kind of error is one line, exit code 2."""

import pytest

from hil_bench.config import ConfigError, list_scenarios, load_run

REQUIRED = {"paper-nodelay", "paper-delay2", "lean-step", "push", "mismatch"}


def test_shipped_scenarios_load():
    assert set(list_scenarios()) >= REQUIRED
    for name in list_scenarios():
        run = load_run(name)
        assert run.steps > 0
    assert load_run("paper-delay2").scenario.delay == 2
    assert load_run("paper-nodelay").scenario.delay == 0
    assert load_run("mismatch").scenario.mismatch.mass == pytest.approx(1.2)


def write(tmp_path, text, name="bad.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    "text, expect",
    [
        ("duration_s = 5.0\nbogus = 1\n", "unknown key 'bogus'"),
        ("[lean]\nkindd = 'eq32'\n", "unknown key 'lean.kindd'"),
        ("duration_s = 'ten'\n", "key 'duration_s' must be a number, got 'ten'"),
        ("seed = 1.5\n", "key 'seed' must be an integer"),
        ("delay = -1\n", "key 'delay' = -1 is out of range: must be >= 0"),
        ("delay = 99\n", "key 'delay' = 99 is out of range: must be <= 6"),
        ("duration_s = 0\n", "key 'duration_s' = 0.0 is out of range: must be > 0"),
        ("[controller]\nmode = 'pid'\n", "key 'controller.mode' = 'pid' is not one of"),
        ("lean = 3\n", "'lean' must be a table"),
        ("duration_s = = 1\n", "not valid TOML"),
    ],
)
def test_scenario_errors_name_file_key_and_problem(tmp_path, text, expect):
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        load_run(str(p))
    msg = str(e.value)
    assert str(p) in msg and expect in msg and "\n" not in msg


def test_vehicle_errors(tmp_path):
    vehicle = (load_run("paper-nodelay").source.parent.parent / "vehicle.toml").read_text()
    write(tmp_path, vehicle.replace("M = 100.0", "M = -5.0"), "vehicle.toml")
    sc = write(tmp_path, 'vehicle = "vehicle.toml"\n', "sc.toml")
    with pytest.raises(ConfigError, match=r"vehicle.toml: key 'body.M' = -5.0 is out of range"):
        load_run(str(sc))
    write(tmp_path, vehicle.replace("R = 0.15 ", "#"), "vehicle.toml")
    with pytest.raises(ConfigError, match=r"vehicle.toml: missing key 'motor.R'"):
        load_run(str(sc))


def test_missing_file_and_unknown_scenario(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_run(str(tmp_path / "nope.toml"))
    with pytest.raises(ConfigError, match="unknown scenario 'nope'"):
        load_run("nope")


@pytest.mark.parametrize(
    "args, expect",
    [
        (["--scenario", "BAD"], "unknown key 'bogus'"),
        (["--scenario", "nope"], "unknown scenario 'nope'"),
        (["--delay", "9"], "--delay = 9 is out of range"),
        (["--duration", "-1"], "--duration = -1.0 is out of range"),
        (["--controller", "pid"], "invalid choice: 'pid'"),
    ],
)
def test_cli_config_errors_are_one_line_exit_2(tmp_path, args, expect, run_cli):
    bad = write(tmp_path, "bogus = 1\n")
    args = [str(bad) if a == "BAD" else a for a in args]
    res = run_cli("sim", *args, "--duration" if "--duration" not in args else "--seed", "1")
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and expect in lines[0], res.stderr
    assert "Traceback" not in res.stderr


def test_every_vehicle_value_says_where_it_comes_from():
    """Each value is the paper's (Table 1) or an assumption with a reason on its line."""
    from hil_bench.config import CONFIG_DIR

    choices = {"type", "substeps"}  # modelling choices, explained in their comments
    for line in (CONFIG_DIR / "vehicle.toml").read_text().splitlines():
        if "=" not in line or line.lstrip().startswith("#"):
            continue
        key, _, rest = line.partition("=")
        comment = rest.partition("#")[2].strip()
        if key.strip() in choices:
            assert comment, line
            continue
        assert comment.startswith("Table 1") or comment.startswith("assumption:"), line
        if comment.startswith("assumption:"):
            assert len(comment.split(":", 1)[1].split()) >= 4, f"no reason given: {line}"


# --- a scenario's [set]: values of the files it uses, by dotted key ----------------------

SET_SCENARIO = """delay = 2
[controller]
mode = "mpc+tdc"
[set]
"mpc.k_pitch" = 150.0
sampling.rate_hz = 200.0        # the nested form is the same key
"controller.predict_delay" = 1
"""


def test_set_table_sets_values_of_the_files_for_this_scenario_only(tmp_path):
    run = load_run(str(write(tmp_path, SET_SCENARIO)))
    assert run.controller.mpc.k_pitch == 150.0 and run.vehicle.sampling.rate_hz == 200.0
    assert run.scenario.controller.predict_delay == 1
    plain = load_run("paper-delay2")  # the files themselves are untouched
    assert plain.controller.mpc.k_pitch == 143.0 and plain.vehicle.sampling.rate_hz == 100.0


def test_command_line_overrides_win_over_set(tmp_path):
    text = SET_SCENARIO + '"delay" = 3\n"controller.mode" = "mpc"\n'
    run = load_run(str(write(tmp_path, text)), controller="none", delay=1, predict_delay=0)
    sc = run.scenario
    assert (sc.controller.mode, sc.delay, sc.controller.predict_delay) == ("none", 1, 0)
    assert load_run(str(write(tmp_path, text))).scenario.delay == 3  # without them: [set]'s


@pytest.mark.parametrize(
    "table, expect",
    [
        ('"mpc.k_pich" = 1.0', "unknown key 'mpc.k_pich'"),
        ('"sampling.rate_hz" = 5000.0', "key 'sampling.rate_hz' = 5000.0 is out of range"),
        ('"sampling.substeps" = 1.5', "key 'sampling.substeps' must be an integer"),
        ('"controller.mode" = "pid"', "key 'controller.mode' = 'pid' is not one of"),
        ('"events.0.t" = 1.0', "unknown key 'events.0.t'"),  # no events in this scenario
        ('vehicle = "other.toml"', "'vehicle' names a file"),
    ],
)
def test_a_bad_set_key_is_one_line_naming_file_and_key(tmp_path, table, expect):
    p = write(tmp_path, f"[set]\n{table}\n")
    with pytest.raises(ConfigError) as e:
        load_run(str(p))
    msg = str(e.value)
    assert msg.startswith(f"{p} [set]: ") and expect in msg and "\n" not in msg, msg


def test_set_must_be_a_table(tmp_path):
    with pytest.raises(ConfigError, match=r"'set' must be a table of dotted keys"):
        load_run(str(write(tmp_path, "set = 3\n")))


def test_a_bad_set_key_on_the_command_line_is_exit_2(tmp_path, run_cli):
    p = write(tmp_path, '[set]\n"mpc.k_pich" = 1.0\n')
    res = run_cli("sim", "--scenario", str(p), "--duration", "1")
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and str(p) in lines[0] and "'mpc.k_pich'" in lines[0], res.stderr


def test_resolved_scenario_of_a_set_scenario_repeats_the_run(tmp_path):
    """The run directory's scenario.toml has no [set]: its vehicle.toml and controller.toml
    hold the values [set] gave, so it repeats fast-500 to the bit."""
    import tomllib

    from hil_bench.api import run_config

    first = run_config(load_run("fast-500", duration_s=1.0), out=tmp_path / "run", rerun=False)
    vehicle = tomllib.loads((tmp_path / "run" / "vehicle.toml").read_text())
    assert vehicle["sampling"] == {"rate_hz": 500.0, "substeps": 1}
    again = run_config(load_run(str(tmp_path / "run" / "scenario.toml")))
    assert "[set]" not in (tmp_path / "run" / "scenario.toml").read_text()
    assert first.arrays.tobytes() == again.arrays.tobytes()
    assert again.summary["rate_hz"] == 500.0 and again.summary["steps"] == 500


# --- issue 19: what is not a regular file, values that leave the controller idle, the keys --


@pytest.mark.parametrize("key", ["controller_settings", "vehicle"])
def test_a_scenario_naming_what_is_not_a_regular_file_is_refused(tmp_path, key, run_cli):
    """/dev/zero never ends and a FIFO's open waits for a writer: both were read forever."""
    import os

    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    for target, kind in (("/dev/zero", "a character device"), (str(fifo), "a FIFO")):
        sc = write(tmp_path, f'{key} = "{target}"\n', "sc.toml")
        res = run_cli("sim", "--scenario", str(sc), "--duration", "1", timeout=20)
        lines = res.stderr.strip().splitlines()
        assert res.returncode == 2 and len(lines) == 1, res.stderr
        assert f"sc.toml: key '{key}' names {target}: not a regular file ({kind})" in lines[0]


def test_a_scenario_at_a_fifo_is_refused(tmp_path, run_cli):
    import os

    fifo = tmp_path / "scenario.toml"
    os.mkfifo(fifo)
    res = run_cli("sim", "--scenario", str(fifo), "--duration", "1", timeout=20)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert f"{fifo}: not a regular file (a FIFO)" in lines[0]


@pytest.mark.parametrize("values, expect", [
    ('"hmpc.iterations" = 0', "key 'hmpc.iterations' = 0 is out of range: must be >= 1"),
    ('"mpc.k_pitch" = 0.0\n"mpc.k_rate" = 0.0\n"mpc.k_speed" = 0.0',
     "k_pitch, k_rate and k_speed are all 0"),
])
def test_values_that_leave_the_controller_idle_are_refused(tmp_path, values, expect):
    """0 iterations gave no torque at all: the vehicle fell, and the run said exit 0."""
    sc = write(tmp_path, f'[controller]\nmode = "hmpc"\n[set]\n{values}\n')
    with pytest.raises(ConfigError, match=expect):
        load_run(str(sc))


def test_the_top_level_unknown_key_message_lists_every_table_of_a_scenario(tmp_path):
    """[faults] and [set] are read apart from the Scenario table, and were missing."""
    import dataclasses

    from hil_bench.config import Scenario

    with pytest.raises(ConfigError) as e:
        load_run(str(write(tmp_path, "fautls = 1\n")))
    allowed = str(e.value).split("allowed here: ")[1].rstrip(")").split(", ")
    assert "faults" in allowed and "set" in allowed
    assert set(allowed) == {f.name for f in dataclasses.fields(Scenario)} | {"faults", "set"}


def test_a_sweep_spec_at_a_fifo_is_refused(tmp_path, run_cli):
    """The sweep's spec is a config file too, read through the same check."""
    import os

    fifo = tmp_path / "spec.toml"
    os.mkfifo(fifo)
    res = run_cli("sweep", str(fifo), "--out", str(tmp_path / "out"), timeout=30)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert f"{fifo}: not a regular file (a FIFO)" in lines[0]
    assert not (tmp_path / "out").exists()
