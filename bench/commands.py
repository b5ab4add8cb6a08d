"""Whole `hafmat` commands side by side: wall time, CPU time and peak memory, tree against tree.

Runs one `hafmat` command line (everything after `--`) with the CLI of each `--tree` (a checkout,
e.g. a `git worktree` of an earlier commit; its packages come first on PYTHONPATH, the venv is this
one), alternating trees for `--repeats` rounds so both see the same load. Each run is its own
process, timed from start to exit; `os.wait4` gives its CPU time (user + system, all threads) and
peak resident memory. In the command, `{tree}` is replaced by the tree's short name (so each
writes its own output) and `{n}` by the round. On a shared, oversubscribed machine the CPU time
is the steadier measure; the wall time is what a user waits.

Run from the repository root:

    .venv/bin/python -m bench.commands --tree /tmp/base --tree . --repeats 2 -- \\
        relight demo_out/astronaut --out /tmp/relit_{tree}_{n}/relit.png \\
        --envmap assets/hdri/blender/studio.exr --turntable 8
"""

import os
import pathlib
import subprocess
import sys
import time

from bench import _common

_CLI = "import sys; from train.cli import main; sys.exit(main())"


def run_once(tree: pathlib.Path, argv: list[str]) -> dict:
    """One `hafmat ARGV` with `tree`'s CLI: {"wall_s", "cpu_s", "peak_rss_mb", "exit"}."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    start = time.perf_counter()
    process = subprocess.Popen(
        [sys.executable, "-c", _CLI, *argv],
        cwd=tree,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    _, status, usage = os.wait4(process.pid, 0)
    wall = time.perf_counter() - start
    process.returncode = os.waitstatus_to_exitcode(status)
    assert process.stderr is not None  # stderr=subprocess.PIPE
    error = process.stderr.read().decode(errors="replace").strip().splitlines()
    process.stderr.close()
    return {
        "wall_s": wall,
        "cpu_s": usage.ru_utime + usage.ru_stime,
        "peak_rss_mb": usage.ru_maxrss / 1024,
        "exit": process.returncode,
        "last_line": error[-1] if error else "",
    }


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = argv[argv.index("--") + 1 :] if "--" in argv else []
    parser = _common.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tree", action="append", required=True, help="a checkout (repeatable)")
    parser.add_argument("--repeats", type=int, default=2, help="rounds over the trees")
    parser.add_argument("--json", default=None, help="also write the rows as JSON")
    args = parser.parse_args(argv[: argv.index("--")] if "--" in argv else argv)
    if not command:
        parser.error("give the hafmat command after --")
    trees = [pathlib.Path(tree).resolve() for tree in args.tree]
    rows = []
    for n in range(args.repeats):
        for tree in trees:
            name = tree.name
            words = [word.replace("{tree}", name).replace("{n}", str(n)) for word in command]
            load = os.getloadavg()[0]
            row = {"tree": name, "round": n, "load": load, **run_once(tree, words)}
            rows.append(row)
            print(_common.format_table([row], list(row)), flush=True)
    columns = ["tree", "round", "load", "wall_s", "cpu_s", "peak_rss_mb", "exit"]
    print(f"\nhafmat {' '.join(command)}\n{_common.cpu_model()}, {_common.usable_cores()} cores")
    print(_common.format_table(rows, columns))
    if args.json:
        _common.write_json(
            args.json, {"machine": _common.machine(), "command": command, "rows": rows}
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
