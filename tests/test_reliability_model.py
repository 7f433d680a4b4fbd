"""URDF problems as one-line ModelErrors (the reliability issue): urdfdom's own stderr lines
folded into the message, and a mimic joint refused as a state joint."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from deflect_cli.errors import ModelError
from deflect_cli.kinematics import RobotModel

from .conftest import ROOT

NO_LIMITS = """<robot name="x">
  <link name="a"/><link name="b"/>
  <joint name="j" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/></joint>
</robot>
"""

GRIPPER = """<robot name="g">
  <link name="base"/><link name="l1"/><link name="f1"/><link name="f2"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="finger1" type="revolute"><parent link="l1"/><child link="f1"/>
    <origin xyz="0.1 0 0"/><axis xyz="0 1 0"/><limit lower="0" upper="1" effort="1" velocity="1"/>
  </joint>
  <joint name="finger2" type="revolute"><parent link="l1"/><child link="f2"/>
    <origin xyz="0.1 0 0"/><axis xyz="0 1 0"/><limit lower="-1" upper="0" effort="1" velocity="1"/>
    <mimic joint="finger1" multiplier="-1" offset="0"/></joint>
</robot>
"""


def test_urdfdom_lines_are_folded_into_one_error(tmp_path: Path,
                                                 capfd: pytest.CaptureFixture[str]) -> None:
    urdf = tmp_path / "nolimits.urdf"
    urdf.write_text(NO_LIMITS)
    with pytest.raises(ModelError) as e:
        RobotModel(urdf, ["j"])
    msg = str(e.value)
    assert "\n" not in msg
    assert "nolimits.urdf" in msg and "does not specify limits" in msg
    assert "joint.cpp" not in msg  # urdfdom's source positions are noise
    out, err = capfd.readouterr()
    assert err == "" and out == ""  # nothing printed past the error


def test_cli_prints_one_line_for_a_broken_urdf(tmp_path: Path) -> None:
    from deflect_cli.io.writer import write_recording

    from .io_fixtures import synthetic_streams

    urdf = tmp_path / "nolimits.urdf"
    urdf.write_text(NO_LIMITS)
    log = write_recording(tmp_path / "r.mcap", synthetic_streams(0.2))
    p = subprocess.run([sys.executable, "-m", "deflect_cli.cli", "inspect", str(log),
                        "--config-skeleton", "--urdf", str(urdf)],
                       capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert lines[0].startswith("deflect: error: ") and "does not specify limits" in lines[0]


def test_mimic_joint_is_not_a_state_joint(tmp_path: Path) -> None:
    from deflect_cli.kinematics import mimic_joints, revolute_joints

    urdf = tmp_path / "gripper.urdf"
    urdf.write_text(GRIPPER)
    assert mimic_joints(urdf) == {"finger2": "finger1"}
    RobotModel(urdf, ["j1", "finger1"])  # the mimicked joint itself is fine
    with pytest.raises(ModelError, match=r"robot\.joints: 'finger2' is a mimic joint.*"
                                         r"follows 'finger1'") as e:
        RobotModel(urdf, ["j1", "finger2"])
    assert "\n" not in str(e.value)
    # the config skeleton does not offer it either
    assert revolute_joints(urdf) == ["j1", "finger1"]


def _heap_script(needs: str, body: str) -> list[int]:
    """Run ``body`` in a fresh interpreter with ``rss()`` (MiB resident) and ``libc`` (malloc
    returning a pointer) defined; the integers it prints (MiB, counts). Skips where the C
    library lacks ``needs``."""
    import ctypes
    import os
    import subprocess
    import sys

    if not hasattr(ctypes.CDLL(None), needs):
        pytest.skip(f"no {needs} in this C library")
    script = ("import ctypes\n"
              "def rss():\n"
              "    return int(open('/proc/self/statm').read().split()[1]) * 4096 >> 20\n"
              "libc = ctypes.CDLL(None)\n"
              "libc.malloc.restype = ctypes.c_void_p\n" + body)
    # glibc's own defaults: without the variables that fix its thresholds (Dask's nannies
    # leave MALLOC_TRIM_THRESHOLD_ in their parent's environment, which ends glibc's dynamic
    # mmap threshold: every 1 MB block was mapped apart without map_large_blocks)
    env = {k: v for k, v in os.environ.items()
           if not k.startswith("MALLOC_") and k != "GLIBC_TUNABLES"}
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          check=False, env=env)
    assert done.returncode == 0, done.stderr
    return [int(v) for v in done.stdout.split()]


@pytest.mark.parametrize("mapped", [False, True])
def test_large_blocks_are_mapped_apart_and_unmapped_when_freed(mapped):
    # glibc: after a mapped 24 MB block is freed, its mmap threshold is 24 MB and 1 MB blocks
    # come from the heap, where a freed block stays resident unless it ends up next to the
    # heap's top (how the heap lies decides; a whole-suite run once saw all 48 trimmed); with
    # map_large_blocks each is mapped apart (bit 2 of its chunk's size word) and leaves the
    # resident set when freed
    count, freed = _heap_script("mallopt", (
        "from deflect_cli.resources import map_large_blocks\n"
        f"assert map_large_blocks() if {mapped} else True\n"
        "def is_mapped(p):\n"
        "    return bool(ctypes.c_size_t.from_address(p - 8).value & 2)\n"
        "big = libc.malloc(24 << 20)\n"
        "assert is_mapped(big)\n"
        "ctypes.memset(big, 1, 24 << 20)\n"
        "libc.free(ctypes.c_void_p(big))\n"
        "blocks, small = [], []\n"
        "for _ in range(48):\n"
        "    blocks.append(libc.malloc(1 << 20))\n"
        "    ctypes.memset(blocks[-1], 1, 1 << 20)\n"
        "    small.append(libc.malloc(128 << 10))\n"
        "count = sum(is_mapped(b) for b in blocks)\n"
        "before = rss()\n"
        "for b in blocks:\n"
        "    libc.free(ctypes.c_void_p(b))\n"
        "print(count, before - rss())\n"))
    if mapped:
        assert count == 48 and freed >= 40, (count, freed)
    else:  # the behaviour the call is there for (if a C library stops doing this, drop it)
        assert count == 0, count


def test_freed_memory_is_handed_back_where_the_c_library_can():
    # glibc's malloc_trim: 64 MB freed into malloc's heap (mallopt: blocks from the heap, not
    # mapped apart, and no trimming by free itself) leave the resident set once trimmed
    [freed] = _heap_script("malloc_trim", (
        "from deflect_cli.resources import release_freed_memory\n"
        "assert libc.mallopt(-3, 1 << 30) and libc.mallopt(-1, 1 << 30)  # M_MMAP_, M_TRIM_\n"
        "blocks = [libc.malloc(1 << 20) for _ in range(64)]\n"
        "for b in blocks:\n"
        "    ctypes.memset(b, 1, 1 << 20)\n"
        "for b in blocks:\n"
        "    libc.free(ctypes.c_void_p(b))\n"
        "before = rss()\n"
        "assert release_freed_memory()\n"
        "print(before - rss())\n"))
    assert freed >= 48, freed
