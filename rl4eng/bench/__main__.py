"""``python -m rl4eng.bench {quality,conditions,speed,sb3} [options]``: run one benchmark."""

from __future__ import annotations

import importlib
import sys

BENCHMARKS = {
    "quality": "rl4eng.bench.quality",
    "conditions": "rl4eng.bench.conditions",
    "speed": "rl4eng.bench.speed",
    "sb3": "rl4eng.bench.sb3",
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in BENCHMARKS:
        given = (
            f"unknown benchmark {argv[0]!r}; " if argv and argv[0] not in ("-h", "--help") else ""
        )
        print(
            f"rl4eng: error: {given}usage: python -m rl4eng.bench {{{','.join(BENCHMARKS)}}} "
            "[options] (add --help after the name for its options)",
            file=sys.stderr,
        )
        return 2 if given or not argv else 0
    module = importlib.import_module(BENCHMARKS[argv[0]])
    return int(module.main(argv[1:]) or 0)


if __name__ == "__main__":
    sys.exit(main())
