"""``python -m rl4eng.bench {quality,conditions,speed,sb3} [options]``: run one benchmark."""

from __future__ import annotations

import importlib
import sys

BENCHMARKS = {
    "quality": ("rl4eng.bench.quality", "every env x algo, 5 seeds, against the quality targets"),
    "conditions": (
        "rl4eng.bench.conditions",
        "a saved agent per algorithm on a condition set (the varying tank), 5 seeds",
    ),
    "plants": (
        "rl4eng.bench.plants",
        "default PPO and DQN on plants declared from their physics vs the tuned PID, 5 seeds",
    ),
    "speed": ("rl4eng.bench.speed", "plant-steps/s, training frames/s, time to target, memory"),
    "sb3": ("rl4eng.bench.sb3", "Stable-Baselines3's PPO and DQN in the same paired comparison"),
}
USAGE = f"usage: python -m rl4eng.bench {{{','.join(BENCHMARKS)}}} [options]"


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("-h", "--help"):
        lines = [USAGE, "", "benchmarks:"]
        lines += [f"  {name:<8} {what}" for name, (_, what) in BENCHMARKS.items()]
        lines += ["", "python -m rl4eng.bench NAME --help lists the options of NAME."]
        print("\n".join(lines))
        return 0
    if not argv or argv[0] not in BENCHMARKS:
        given = f"unknown benchmark {argv[0]!r}" if argv else "no benchmark given"
        print(f"rl4eng: error: {given}: {USAGE} (--help lists them)", file=sys.stderr)
        return 2
    from rl4eng.errors import ConfigError, PluginError

    try:  # a broken plant plugin fails the imports: one line, as the other commands say it
        module = importlib.import_module(BENCHMARKS[argv[0]][0])
    except PluginError as exc:
        print(f"rl4eng: error: {exc}", file=sys.stderr)
        return 2
    try:
        return int(module.main(argv[1:]) or 0)
    except ConfigError as exc:  # e.g. a symbolic link planted at one of its outputs
        print(f"rl4eng: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
