"""numba's on-disk cache, one directory per version of the kernels' sources
(deflect_cli/kernelcache.py): a kernel never loads machine code compiled against another
version of the kernels it calls."""

from __future__ import annotations

import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

from deflect_cli import kernelcache
from deflect_cli.kernelcache import PREFIX, kernel_sources_digest, use_versioned_cache

# A package whose cached kernel calls a kernel of another module, as the tick loop does
_OUTER = """
import numba
from {pkg}.inner import g

@numba.njit(cache=True)
def f():
    return g() + 1
"""
_INNER = """
import numba

@numba.njit
def g():
    return {value}
"""
_INIT = """
from deflect_cli.kernelcache import use_versioned_cache
from pathlib import Path
if {versioned}:
    use_versioned_cache(Path(__file__).parent)
"""


def _package(root: Path, name: str, value: int, versioned: bool) -> None:
    pkg = root / name
    pkg.mkdir(exist_ok=True)
    (pkg / "__init__.py").write_text(_INIT.format(versioned=versioned))
    (pkg / "outer.py").write_text(_OUTER.format(pkg=name))
    (pkg / "inner.py").write_text(_INNER.format(value=value))


def _f(root: Path, name: str, cache: Path) -> int:
    env = {"PYTHONPATH": f"{root}:{Path(kernelcache.__file__).parents[1]}",
           "NUMBA_CACHE_DIR": str(cache), "PATH": "/usr/bin:/bin"}
    done = subprocess.run([sys.executable, "-c", f"from {name}.outer import f; print(f())"],
                          capture_output=True, text=True, env=env, check=False)
    assert done.returncode == 0, done.stderr
    return int(done.stdout)


def test_a_changed_inner_kernel_is_recompiled_not_loaded_stale(tmp_path):
    for versioned in (False, True):
        name = f"pkg_{int(versioned)}"
        cache = tmp_path / f"cache_{int(versioned)}"
        _package(tmp_path, name, 1, versioned)
        assert _f(tmp_path, name, cache) == 2
        _package(tmp_path, name, 41, versioned)  # only the called module changes
        got = _f(tmp_path, name, cache)
        if versioned:
            assert got == 42
        else:  # numba's own cache: the stale machine code (why kernelcache exists)
            assert got == 2
    assert [p.name[:len(PREFIX)] for p in (tmp_path / "cache_1").iterdir()] == [PREFIX] * 2


def test_the_digest_follows_the_numba_modules_only(tmp_path):
    pkg = tmp_path / "p"
    shutil.copytree(Path(kernelcache.__file__).parent, pkg,
                    ignore=shutil.ignore_patterns("__pycache__"))
    before = kernel_sources_digest(pkg)
    assert before == kernel_sources_digest(Path(kernelcache.__file__).parent)
    cli = pkg / "cli.py"
    assert b"numba" not in cli.read_bytes()
    cli.write_text(cli.read_text() + "\n# a change outside the kernels\n")
    assert kernel_sources_digest(pkg) == before
    kernels = pkg / "sensors" / "kernels.py"
    kernels.write_text(kernels.read_text() + "\n# a change to a kernel's module\n")
    assert kernel_sources_digest(pkg) != before


def test_the_cache_directory_is_the_given_one_or_beside_the_package(tmp_path):
    digest = kernel_sources_digest()
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "c")}
    got = use_versioned_cache(environ=env)
    assert got == tmp_path / "c" / f"{PREFIX}{digest}" and env["NUMBA_CACHE_DIR"] == str(got)
    # a process started by deflect inherits the versioned directory: the same one again
    assert use_versioned_cache(environ=env) == got
    # another version's directory inherited: this version's beside it
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "c" / f"{PREFIX}0123456789abcdef")}
    assert use_versioned_cache(environ=env) == got
    # unset: beside the package (its __pycache__), where that is writable
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "k.py").write_text("import numba\n")
    env = {}
    assert use_versioned_cache(pkg, environ=env) == (pkg / "__pycache__" / "numba"
                                                     / f"{PREFIX}{kernel_sources_digest(pkg)}")


def test_deflect_points_numba_at_this_versions_directory(tmp_path):
    code = textwrap.dedent("""
        import deflect_cli, numba, os
        from deflect_cli.kernelcache import kernel_sources_digest
        print(numba.config.CACHE_DIR)
        print(os.environ["NUMBA_CACHE_DIR"])
        print(kernel_sources_digest())
    """)
    env = {"NUMBA_CACHE_DIR": str(tmp_path), "PATH": "/usr/bin:/bin",
           "PYTHONPATH": str(Path(kernelcache.__file__).parents[1])}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, check=True)
    numba_dir, env_dir, digest = done.stdout.split()
    assert numba_dir == env_dir == str(tmp_path / f"{PREFIX}{digest}")
