"""Names that become paths stay inside their folder, whatever their spelling."""

import pytest

from uges_cli.errors import UsageError
from uges_cli.storage.names import MAX_NAME, check_name, safe_child


@pytest.mark.parametrize("name", [
    "mix", "soa-v0", "naive_s0", "a.b", "A1", "x" * MAX_NAME, "mix-v10", "run.2024-01-01",
])
def test_good_names_become_children(tmp_path, name):
    assert safe_child(tmp_path, name, "training run name") == tmp_path / name


@pytest.mark.parametrize("name,why", [
    ("../../escape", "'..'|contains '/'"),
    ("..", "'..'|starts with '.'"),
    (".", "'.'|starts with '.'"),
    ("a/b", "contains '/'"),
    ("/etc", "absolute path"),
    ("//srv/x", "absolute path"),
    ("", "is empty"),
    (".hidden", "starts with '.'"),
    ("a\x00b", "NUL"),
    ("x" * (MAX_NAME + 1), "characters long"),
    ("caf\u00e9", "non-ASCII"),  # NFC
    ("cafe\u0301", "non-ASCII"),  # NFD: prints like the one above
    ("\uff41bc", "non-ASCII"),  # full-width 'a'
    ("a b", "contains ' '"),
    ("a\nb", "control character"),
    ("-rf", "starts with '-'"),
    ("_x", "starts with '_'"),
    ("a\\..\\b", "contains"),
    ("C:\\x", "absolute path"),
    ("~", "contains '~'"),
    ("$HOME", "contains '\\$'"),
])
def test_bad_names_are_usage_errors(tmp_path, name, why):
    with pytest.raises(UsageError, match=why) as info:
        safe_child(tmp_path, name, "training run name")
    msg = str(info.value)
    assert msg.startswith("invalid training run name ") and "\n" not in msg
    assert info.value.exit_code == 2
    assert list(tmp_path.iterdir()) == []  # nothing made


def test_non_string_names_are_refused(tmp_path):
    with pytest.raises(UsageError, match="not a string"):
        safe_child(tmp_path, 3, "recipe name")


def test_namespaces_only_when_allowed_and_each_part_checked(tmp_path):
    assert safe_child(tmp_path, "monolith/expert-v0", "dataset id", namespaced=True) == tmp_path / "monolith" / "expert-v0"
    assert safe_child(tmp_path, "D4RL/door/human-v2", "dataset id", namespaced=True).parts[-3:] == ("D4RL", "door", "human-v2")
    for bad in ("monolith/../x", "a//b", "a/", "/a/b", "a/.b", "a/b c", "../a"):
        with pytest.raises(UsageError):
            safe_child(tmp_path, bad, "dataset id", namespaced=True)
    with pytest.raises(UsageError, match="contains '/'"):
        safe_child(tmp_path, "monolith/expert-v0", "dataset name")


def test_check_name_returns_the_name():
    assert check_name("ok-1", "report name") == "ok-1"
