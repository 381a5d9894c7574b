"""docs/experiments' summary tables are what the committed study records say, not hand-kept copies."""
import pathlib

from uav_ipp_sim.terrain import GENERATED_SCENARIOS
from uav_ipp_train.learning import recipe_table_cli
from uav_ipp_train.learning.experiments import recipe_table

DOCS = pathlib.Path(__file__).resolve().parents[1] / 'docs' / 'experiments'


def test_at_a_glance_table_is_rebuilt_from_the_records():
    studies = recipe_table_cli.studies_under([DOCS])
    table = recipe_table(studies, GENERATED_SCENARIOS, recipe_table_cli.GRID_ENCODERS)
    assert table in (DOCS / 'README.md').read_text(), \
        'docs/experiments/README.md "At a glance" differs from `recipe_table docs/experiments`: paste its output'
    assert '| strip | ae |' in table and table.count('\n') == 2 + 4 * 4


def test_recipe_table_cli_refuses_a_folder_without_studies(tmp_path, capsys):
    assert recipe_table_cli.main([str(tmp_path)]) == 1
    assert 'no evaluation.json' in capsys.readouterr().err
