"""docs/experiments' summary tables are what the committed study records say, not hand-kept copies."""
import pathlib

from uav_ipp_train.learning import recipe_table_cli

DOCS = pathlib.Path(__file__).resolve().parents[1] / 'docs' / 'experiments'


def test_at_a_glance_table_is_rebuilt_from_the_records(capsys):
    assert recipe_table_cli.main([str(DOCS)]) == 0
    table = capsys.readouterr().out
    assert table in (DOCS / 'README.md').read_text(), \
        'docs/experiments/README.md "At a glance" differs from `recipe_table docs/experiments`: paste its output'
    assert '| strip | ae |' in table and table.count('\n') == 2 + 4 * 4


def test_recipe_table_refuses_a_folder_without_studies_and_names_a_broken_record(tmp_path, capsys):
    assert recipe_table_cli.main([str(tmp_path)]) == 1
    assert 'no evaluation.json' in capsys.readouterr().err
    (tmp_path / 'study').mkdir()
    (tmp_path / 'study' / 'evaluation.json').write_text('{"preset": {"cycles": 80}, "across_')   # cut mid-write
    assert recipe_table_cli.main([str(tmp_path)]) == 2
    assert 'study/evaluation.json: not a readable evaluation.json' in capsys.readouterr().err
