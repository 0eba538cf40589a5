"""Names that become paths stay inside their folder, whatever their spelling."""

import pytest

from uges_cli.errors import UsageError
from uges_cli.storage.atomic import safe_rmtree
from uges_cli.storage.names import MAX_NAME, check_name, safe_child
from uges_cli.run.run_dir import safe_child as safe_child_from_runs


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


def test_check_name_returns_the_name_and_runs_reexports():
    assert check_name("ok-1", "report name") == "ok-1"
    assert safe_child_from_runs is safe_child


def test_safe_rmtree_refuses_outside_root(tmp_path):
    root = tmp_path / "run"
    (root / "train" / "a").mkdir(parents=True)
    outside = tmp_path / "precious"
    outside.mkdir()
    (outside / "f").write_text("keep")
    with pytest.raises(Exception, match="not inside"):
        safe_rmtree(root / "train" / ".." / ".." / "precious", root)
    with pytest.raises(Exception, match="not inside"):
        safe_rmtree(root, root)
    # A symlink inside the run pointing outside is removed as a link, never followed.
    (root / "train" / "link").symlink_to(outside)
    safe_rmtree(root / "train" / "link", root)
    assert (outside / "f").read_text() == "keep" and not (root / "train" / "link").exists()
    safe_rmtree(root / "train" / "a", root)
    assert not (root / "train" / "a").exists()


def test_run_places_refuse_escaping_names(tmp_path):
    from uges_cli.run.run_dir import RunDir

    run = RunDir(tmp_path / "run")
    assert run.train_dir("naive-s0") == tmp_path / "run" / "train" / "naive-s0"
    assert run.dataset_path("mix") == tmp_path / "run" / "datasets" / "mix-v0"
    for bad in ("../../escape", "a/b", str(tmp_path / "abs"), "", "..", "a//b", "a/../b", "a/"):
        for place in (run.train_dir, run.agent_dir, run.dataset_path):
            if bad == "a/b" and place == run.dataset_path:
                continue  # a Minari namespace: datasets/a/b-v0 (each part checked)
            with pytest.raises(UsageError):
                place(bad)
    assert run.dataset_path("a/b") == tmp_path / "run" / "datasets" / "a" / "b-v0"
    assert not (tmp_path / "run").exists() and not (tmp_path / "escape").exists()


@pytest.mark.parametrize("content", [b"{not json", b"\x89PNG\r\n\x1a\n\x00", b"[1, 2]", b'{"entries": 3}'])
def test_prepare_to_write_refuses_a_damaged_manifest_before_writing(tmp_path, content):
    from uges_cli.errors import UgesError
    from uges_cli.run.run_dir import RunDir

    (tmp_path / "manifest.json").write_bytes(content)
    with pytest.raises(UgesError, match=r"manifest \S*manifest\.json( is | holds |: )") as info:
        RunDir(tmp_path).prepare_to_write()
    assert "\n" not in str(info.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["manifest.json"]
    assert (tmp_path / "manifest.json").read_bytes() == content
