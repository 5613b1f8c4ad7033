"""What a policy does in each ABR session: the per-session table of QoE, bitrate, rebuffering
and switches, from the actions and rewards of any rollout (``idb_jax.rollout.Trajectory``).

The rebuffering time is read back from the reward, which is linear in it (docs/ENVS.md, "One
step", step 4): ``rebuffer_s = (r_mbps - smoothness_penalty * |change| - reward) /
rebuffer_penalty``, exact up to float32 rounding (``tests/test_abr_trace_sets.py`` checks it
against the step's ``info``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs.abr.params import ABRParams

SESSION_COLUMNS = ("qoe", "bitrate_kbps", "rebuffer_s", "switches")
"""The per-session quantities of ``session_stats``, in table order."""


def session_stats(
    params: ABRParams, action: jnp.ndarray, reward: jnp.ndarray, mask: jnp.ndarray
) -> dict[str, np.ndarray]:
    """Per session (rows of ``[..., T]`` arrays): ``qoe`` (the sum of the rewards),
    ``bitrate_kbps`` (mean over the chunks), ``rebuffer_s`` (total), ``switches`` (chunks
    whose bitrate differs from the last one's) and ``bitrate_share`` ``[..., num_bitrates]``
    (the fraction of chunks at each bitrate)."""
    action = jnp.asarray(action, jnp.int32)
    valid = jnp.asarray(mask, jnp.float32)
    chunks = jnp.maximum(valid.sum(-1), 1.0)
    mbps = params.bitrates_mbps[action]
    previous = jnp.concatenate([action[..., :1], action[..., :-1]], axis=-1)
    switched = (action != previous).astype(jnp.float32) * valid
    change = jnp.abs(mbps - params.bitrates_mbps[previous])
    rebuffer = (mbps - params.smoothness_penalty * change - reward) / params.rebuffer_penalty
    share = (jax.nn.one_hot(action, params.num_bitrates) * valid[..., None]).sum(-2)
    share = share / chunks[..., None]
    out = {
        "qoe": (reward * valid).sum(-1),
        "bitrate_kbps": (params.bitrates_kbps[action] * valid).sum(-1) / chunks,
        "rebuffer_s": (jnp.maximum(rebuffer, 0.0) * valid).sum(-1),
        "switches": switched.sum(-1),
        "bitrate_share": share,
    }
    return {k: np.asarray(v) for k, v in out.items()}


def session_table(rows: dict[str, dict[str, np.ndarray]], title: str = "") -> str:
    """A markdown table, one row per policy: the mean over sessions of each of
    ``SESSION_COLUMNS`` and the share of chunks at each bitrate (``session_stats`` records)."""
    first = next(iter(rows.values()))
    num_bitrates = first["bitrate_share"].shape[-1]
    head = ["policy", "QoE", "bitrate (kbps)", "rebuffer (s)", "switches"]
    head += [f"b{b}" for b in range(num_bitrates)]
    lines = ([title, ""] if title else []) + [
        "| " + " | ".join(head) + " |",
        "| --- |" + " ---: |" * (len(head) - 1),
    ]
    for name, stats in rows.items():
        share = np.asarray(stats["bitrate_share"]).reshape(-1, num_bitrates).mean(0)
        cells = [f"{np.mean(stats['qoe']):.1f}", f"{np.mean(stats['bitrate_kbps']):.0f}"]
        cells += [f"{np.mean(stats['rebuffer_s']):.1f}", f"{np.mean(stats['switches']):.1f}"]
        cells += [f"{s:.2f}" for s in share]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
