"""Table 2 on the training viewpoint with all four learned rows, and paired comparisons.

Base and Ours come from ``docs/results/random_training_episodes.jsonl``, Base-L and VP-VLA-style
from ``docs/results/baselines_random_episodes.jsonl``: the same 200 scenes and prompts per
setting (random protocol, seed 0). Prints the markdown table (success, Wilson 95 %, median
closest approach of the gripper to the instructed handle) and, per setting, McNemar's test of
Ours against each baseline on the scenes both ran. Run from the repository root.
"""

from __future__ import annotations

import collections
import json
import math
import statistics
from pathlib import Path

from cueflow_rt.eval.episode import EpisodeRecord
from cueflow_rt.eval.stats import wilson

FILES = (
    "docs/results/random_training_episodes.jsonl",
    "docs/results/baselines_random_episodes.jsonl",
)
ROWS = ("Base", "Base-L", "VP-VLA-style", "Ours")
SETTINGS = ("I", "II", "III")

Episodes = dict[str, EpisodeRecord]  # scene key -> record


def by_method_and_setting() -> dict[tuple[str, str], Episodes]:
    table: dict[tuple[str, str], Episodes] = collections.defaultdict(dict)
    for path in FILES:
        for line in Path(path).read_text().splitlines():
            record = EpisodeRecord.from_json(json.loads(line))
            table[(record.method, record.episode.setting)][record.episode.key] = record
    return table


def row(method: str, table: dict[tuple[str, str], Episodes]) -> str:
    cells, closest = [], []
    for setting in SETTINGS:
        episodes = list(table[(method, setting)].values())
        rate = wilson(sum(e.success for e in episodes), len(episodes))
        cells.append(
            f"{100 * rate.value:.1f} [{100 * rate.low:.1f}, {100 * rate.high:.1f}] "
            f"({rate.successes}/{rate.trials})"
        )
        approach = [e.closest_approach_m for e in episodes if e.closest_approach_m is not None]
        closest.append(f"{100 * statistics.median(approach):.1f}")
    return f"| {method} | " + " | ".join(cells) + " | " + " / ".join(closest) + " |"


def mcnemar(a: Episodes, b: Episodes) -> str:
    scenes = set(a) & set(b)
    only_a = sum(a[k].success and not b[k].success for k in scenes)
    only_b = sum(b[k].success and not a[k].success for k in scenes)
    both = sum(a[k].success and b[k].success for k in scenes)
    discordant = only_a + only_b
    chi2 = (abs(only_a - only_b) - 1) ** 2 / discordant if discordant else 0.0
    p = math.erfc(math.sqrt(chi2 / 2))  # chi-square with one degree of freedom
    return (
        f"{len(scenes)} scenes: both {both}, Ours alone {only_a}, the other alone {only_b}; "
        f"McNemar chi2 {chi2:.2f}, p {p:.4f}"
    )


def main() -> None:
    table = by_method_and_setting()
    print(
        "| method | setting I | setting II | setting III | median closest approach I / II / III (cm) |"
    )
    print("|---|---:|---:|---:|---:|")
    for method in ROWS:
        print(row(method, table))
    print()
    for other in ("VP-VLA-style", "Base-L", "Base"):
        for setting in SETTINGS:
            result = mcnemar(table[("Ours", setting)], table[(other, setting)])
            print(f"- Ours vs {other}, setting {setting}: {result}")


if __name__ == "__main__":
    main()
