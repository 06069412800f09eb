import pytest
from typer.testing import CliRunner

from vbm.common.config import ConfigError, load_config
from vbm.sim.world.config import SceneConfig


@pytest.mark.parametrize(
    "values, field",
    [
        ({"table_length": -1.0}, "table_length"),
        ({"table_length": 6.0}, "table_length"),
        ({"n_obstacles": (0, 400)}, "n_obstacles"),
        ({"n_obstacles": (3, 1)}, "n_obstacles"),
        ({"cube_size": 0}, "cube_size"),
        ({"obstacle_height": (0.05, 0.5)}, "obstacle_height"),
    ],
)
def test_bad_values_name_the_field(values, field):
    with pytest.raises(ConfigError) as exc:
        load_config(SceneConfig, values)
    msg = str(exc.value)
    assert field in msg and "\n" not in msg


def test_unknown_field():
    with pytest.raises(ConfigError, match="table_colour"):
        load_config(SceneConfig, {"table_colour": "red"})


def test_cli_bad_config_is_one_line(tmp_path):
    from vbm.sim.studies.tables import eval_app

    bad = tmp_path / "bad.yaml"
    bad.write_text("table_length: -2\n")
    res = CliRunner().invoke(eval_app, ["baselines", "--scenes", "1", "--config", str(bad), "--quiet"])
    assert res.exit_code == 2
    lines = [ln for ln in res.output.strip().splitlines() if ln]
    assert len(lines) == 1 and "table_length" in lines[0] and "Traceback" not in res.output
