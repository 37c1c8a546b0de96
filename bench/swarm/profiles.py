"""py-spy's raw output summarised: self and inclusive shares per function."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any


def informative_frames(inclusive: list[tuple[str, float]]) -> list[tuple[str, float]]:
    """Inclusive entries without the frames every sample of a thread has (runpy, main, run, thread names)."""
    boring = ("<frozen runpy>", "<module>", "thread (", "Thread._bootstrap", "Thread.run", " main (", ".run (")
    return [(name, share) for name, share in inclusive if not any(b in name or name.startswith(b.strip())
                                                                 for b in boring)]


def summarize_profile(raw: Path, top: int = 30) -> dict[str, Any]:
    """Self and inclusive sample shares per function from py-spy's raw (collapsed) output."""
    self_counts: dict[str, int] = {}
    incl_counts: dict[str, int] = {}
    total = 0
    for line in raw.read_text(errors="replace").splitlines():
        stack, _, count_text = line.rpartition(" ")
        if not count_text.isdigit():
            continue
        count = int(count_text)
        total += count
        frames = [re.sub(r":\d+\)$", ")", f.strip()) for f in stack.split(";") if f.strip()]
        frames = [re.sub(r"\(/[^)]*/(site-packages|lib/python3\.\d+|main)/", "(", f) for f in frames]
        if not frames:
            continue
        self_counts[frames[-1]] = self_counts.get(frames[-1], 0) + count
        for f in set(frames):
            incl_counts[f] = incl_counts.get(f, 0) + count

    def share(d: dict[str, int]) -> list[tuple[str, float]]:
        return [(k, round(100.0 * v / total, 1)) for k, v in sorted(d.items(), key=lambda kv: -kv[1])[:top]]

    return {"samples": total, "self_pct": share(self_counts), "inclusive_pct": share(incl_counts)}
