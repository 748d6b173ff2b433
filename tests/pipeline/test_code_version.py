"""Result files name the egoflow commit that wrote them (`pipeline.results.code_version`)."""

from __future__ import annotations

import shutil
import subprocess

import pytest

from pipeline.results import code_version, code_versions_of

pytestmark = pytest.mark.skipif(shutil.which("git") is None, reason="needs git")


def _git(root, *args):
    return subprocess.run(["git", "-C", str(root), "-c", "user.name=t", "-c", "user.email=t@t", "-c", "commit.gpgsign=false",
                           "-c", "core.hooksPath=/dev/null", *args],
                          check=True, capture_output=True, text=True).stdout.strip()


def test_code_version_is_the_commit_and_says_when_tracked_files_changed(tmp_path, monkeypatch):
    repo = tmp_path / "a repo"  # a space in the path (a checkout under "My Projects")
    repo.mkdir()
    _git(repo, "init", "-q")
    (repo / "a.py").write_text("x = 1\n")
    _git(repo, "add", "a.py")
    _git(repo, "commit", "-q", "-m", "one")
    head = _git(repo, "rev-parse", "HEAD")
    assert code_version(repo) == head
    (repo / "untracked.txt").write_text("results are not code\n")
    assert code_version(repo) == head  # untracked files (result folders) do not count
    (repo / "a.py").write_text("x = 2\n")
    assert code_version(repo) == head + "+modified"
    # Git's own environment (inside a hook) must not point it at another repository.
    monkeypatch.setenv("GIT_DIR", str(tmp_path / "elsewhere" / ".git"))
    assert code_version(repo) == head + "+modified"
    monkeypatch.delenv("GIT_DIR")
    # A folder inside a repository is not a checkout of its own; outside any: unknown.
    (repo / "sub").mkdir()
    assert code_version(repo / "sub") == "unknown"
    plain = tmp_path / "plain"
    plain.mkdir()
    assert code_version(plain) == "unknown"


def test_code_versions_of_lists_each_commit_once_and_marks_old_episodes():
    eps = [{"egoflow_code": "b"}, {"egoflow_code": "a"}, {"egoflow_code": "b"}]
    assert code_versions_of(eps) == ["a", "b"]
    assert code_versions_of(eps + [{"seed": 1}]) == ["a", "b", "unrecorded"]  # an episode from before the key
