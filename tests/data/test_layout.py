"""RootGuard: what Path.resolve would say of a manifest path, with each folder resolved once."""

from pathlib import Path

from activegeo.data.layout import RootGuard


def _leaves_by_resolve(root: Path, rel: str) -> bool:
    return not (root / rel).resolve().is_relative_to(root.resolve())


def test_paths_inside_outside_and_through_links(tmp_path):
    root, outside = tmp_path / "data", tmp_path / "elsewhere"
    (root / "test" / "drone" / "s1").mkdir(parents=True)
    (root / "test" / "drone" / "s1" / "image-01.png").write_bytes(b"x")
    outside.mkdir()
    (outside / "secret.png").write_bytes(b"y")
    (root / "test" / "drone" / "s1" / "image-02.png").symlink_to(outside / "secret.png")  # a file link out
    (root / "test" / "drone" / "s2").symlink_to(outside, target_is_directory=True)  # a folder link out
    (root / "test" / "drone" / "s3").symlink_to(root / "test" / "drone" / "s1")  # a link that stays in
    guard = RootGuard(root)
    cases = ["test/drone/s1/image-01.png", "test/drone/s1/image-02.png", "test/drone/s2/secret.png",
             "test/drone/s3/image-01.png", "test/drone/s1/missing.png", "test/drone/s1/", ".", "a//b.png"]
    for rel in cases:
        leaves = guard.problem(rel) is not None
        assert leaves == _leaves_by_resolve(root, rel), rel
    assert guard.problem("test/drone/s2/secret.png") == "path 'test/drone/s2/secret.png' leaves the dataset root"
    assert guard.problem("test/drone/s1/image-02.png") is not None
    assert guard.problem("test/drone/s3/image-01.png") is None


def test_lexical_refusals():
    guard = RootGuard(Path("/nonexistent/root"))
    assert guard.problem("/etc/passwd") == "absolute path '/etc/passwd'"
    assert guard.problem("") == "absolute path ''"
    assert guard.problem("test/../../x.png") == "path 'test/../../x.png' contains '..'"
    assert guard.problem("test\\..\\x.png") == "path 'test\\..\\x.png' contains '..'"
