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
