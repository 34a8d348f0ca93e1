"""The public namespace: every exported name resolves, and the README's core calls are there."""

import subprocess
import sys

import tissuecarto


def test_every_exported_name_resolves():
    missing = [name for name in tissuecarto.__all__ if not hasattr(tissuecarto, name)]
    assert missing == []


def test_readme_core_calls_are_exported():
    from tissuecarto import io, projection, propagation, registration, uv

    assert tissuecarto.propagate is propagation.propagate
    assert tissuecarto.project is projection.project
    assert tissuecarto.register is registration.register
    assert tissuecarto.cylindrical_uv is uv.cylindrical_uv
    assert tissuecarto.read_mesh is io.read_mesh


def test_cli_lists_every_subcommand():
    out = subprocess.run([sys.executable, "-m", "tissuecarto", "--help"], capture_output=True,
                         text=True, check=True).stdout
    for cmd in ("demo", "info", "uv", "project", "register", "wrap", "movie", "segment"):
        assert f"    {cmd}" in out
