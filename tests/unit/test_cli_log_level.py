"""MRSLAM_LOG sets every fleet command's log level; a value that is not a level exits 2."""

from fleet import cli


def test_a_bad_log_level_exits_2_with_one_line(monkeypatch, capsys):
    monkeypatch.setenv("MRSLAM_LOG", "loud")
    assert cli.main(["check", "nonexistent.toml"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["fleet: MRSLAM_LOG='LOUD' is not a log level (DEBUG, INFO, WARNING, ERROR)"]


def test_a_level_in_any_case_is_accepted(monkeypatch, capsys):
    monkeypatch.setenv("MRSLAM_LOG", "debug")
    assert cli.main(["--help"]) == 0
    assert "MRSLAM_LOG" not in capsys.readouterr().err
