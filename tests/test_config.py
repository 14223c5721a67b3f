import math

import pytest

from capillary.config import ConfigError, RunConfig, example_toml, load_config, parse_config
from capillary.params import PhysicalParams, mol_per_m3_to_ug_per_um3


def test_defaults_are_table_2():
    p = RunConfig().physics
    assert (p.D, p.c_mat, p.mu, p.B) == (1.7e3, 0.07, 1e-3, 141.0)
    # 0.07 mol/m^3 * 32 g/mol = 2.24 g/m^3 = 2.24e-12 ug/um^3 (verification.md)
    assert p.c_mat_ug_um3 == pytest.approx(2.24e-12, rel=1e-12)


def test_unit_conversion():
    assert mol_per_m3_to_ug_per_um3(1.0) == pytest.approx(32e-12, rel=1e-14)


def test_example_parses_and_is_complete():
    text = example_toml()
    cfg = parse_config(text)
    assert cfg == RunConfig()
    for section in ("[physics]", "[geometry]", "[mesh]", "[flow]", "[transport]", "[sweep]", "[output]"):
        assert section in text


def test_config_is_frozen():
    cfg = RunConfig()
    with pytest.raises(Exception):
        cfg.physics.D = 1.0  # type: ignore[misc]


@pytest.mark.parametrize(
    "text, key, allowed",
    [
        ("[physics]\nDD = 1.0\n", "physics.DD", "allowed keys: B, D, c_mat, mu"),
        ("[physics]\nD = 'fast'\n", "physics.D", "expected a finite number > 0 (um^2/s), got 'fast'"),
        ("[physics]\nD = -1.0\n", "physics.D", "> 0"),
        ("[physics]\nmu = 0\n", "physics.mu", "> 0"),
        ("[physics]\nB = nan\n", "physics.B", "not finite"),
        ("[physics]\nc_mat = inf\n", "physics.c_mat", "not finite"),
        ("[mesh]\nsize = -4\n", "mesh.size", "a finite number > 0"),
        ("[flow]\nsolver = 'lu'\n", "flow.solver", "one of 'fieldsplit', 'mumps'"),
        ("[flow]\nksp_max_it = 1.5\n", "flow.ksp_max_it", "an integer > 0"),
        ("[transport]\nsupg = 1\n", "transport.supg", "true or false"),
        ("[sweep]\nvalues = [1.0, -2.0]\n", "sweep.values[1]", "> 0"),
        ("[sweep]\ndP_min = 5.0\ndP_max = 1.0\n", "sweep.dP_max", ">= sweep.dP_min"),
        ("[nonsense]\n", "nonsense", "allowed keys"),
        ("physics = 3\n", "physics", "expected a table"),
    ],
)
def test_rejected_with_key_named(text, key, allowed):
    with pytest.raises(ConfigError) as err:
        parse_config(text)
    msg = str(err.value)
    assert msg.startswith(key), msg
    assert allowed in msg, msg


def test_load_config_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[physics\nD=1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)
    good = tmp_path / "good.toml"
    good.write_text("[physics]\nD = 2000\n[sweep]\nvalues = [1, 2]\n")
    cfg = load_config(good)
    assert cfg.physics.D == 2000.0 and isinstance(cfg.physics.D, float)
    assert cfg.sweep.pressures() == (1.0, 2.0)


def test_sweep_is_log_spaced():
    s = RunConfig().sweep
    p = s.pressures()
    assert len(p) == s.n_points and p[0] == pytest.approx(0.5) and p[-1] == pytest.approx(20.0)
    ratios = [b / a for a, b in zip(p, p[1:])]
    assert max(ratios) == pytest.approx(min(ratios), rel=1e-12)


def test_physical_params_direct_validation():
    with pytest.raises(ValueError, match="physics.D"):
        PhysicalParams(D=-1.0)
    assert PhysicalParams().peclet_eff(u0=100.0, R0=5.0) == pytest.approx(141 * 100 * 5 / 1700)
    assert math.isfinite(PhysicalParams().c_mat_ug_um3)
