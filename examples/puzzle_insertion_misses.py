"""Why a puzzle piece does not go in: where each piece sat in the hand and how far from its hole it came down.

For every episode and piece it prints the piece's offset in the hand when it was first lifted (millimetres,
TCP frame: y runs along the pads, the direction the demonstrations' grasps vary in and the tactile image
shows), the piece's offset from its hole (board frame) when it first came down to the board's top face,
and whether it went in; then, per piece, the mean miss of the pieces that went in and of those that did
not, the correlation of the miss with the in-hand offset, and the slope of the miss along the pads on that
offset: -1 for a carry blind to it, 0 for one that corrects for it. The hole leaves 3 mm on each side.

    python examples/puzzle_insertion_misses.py runs/puzzle/policies/rgb_only.json --seeds 1000-1019

With ``--scripted`` the scripted expert runs instead, and with ``--blind`` it carries every piece as if it sat
centred between the pads (what a policy that cannot feel the in-hand offset would do):

    python examples/puzzle_insertion_misses.py --scripted --blind --seeds 0-29
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from consensus_cli.evaluation.rollout import run_episode
from consensus_cli.sim import make_env
from consensus_cli.sim.tasks.puzzle_insertion import PIECES, PuzzleExpert

NEAR_TOP = 0.012  # a piece whose bottom is this close to the board's top face has come down to the board


class PieceWatcher:
    """Follows both pieces through one episode, step by step."""

    def __init__(self, env):
        self.env = env.unwrapped
        self.rows = {pc: {"in_hand": None, "miss": None, "inserted": False} for pc in PIECES}
        self.lifted_clear = {pc: False for pc in PIECES}  # True once carried above the board

    def step(self) -> None:
        u, task = self.env, self.env.task
        for pc in PIECES:
            st = task.piece_status(u.client, pc)
            held = u.held_by_both(task.piece_uids[pc])
            row = self.rows[pc]
            if held and st["bottom_z"] > 0.03 and row["in_hand"] is None:
                pos, _ = task.piece_pose(u.client, pc)
                tcp, R = u.robot.tcp_pose()
                row["in_hand"] = 1000 * (R.T @ (pos - tcp))
            if held and st["bottom_z"] > task.board_top_z + 0.03:
                self.lifted_clear[pc] = True  # carried high again: the next descent is a new attempt
            if held and st["bottom_z"] < task.board_top_z + NEAR_TOP and self.lifted_clear[pc]:
                self.lifted_clear[pc] = False
                if row["miss"] is None:  # the first attempt
                    row["miss"] = 1000 * st["hole_offset"]
            row["inserted"] = row["inserted"] or st["inserted"]


def watched(env):
    """The env with a PieceWatcher called after every step (``env.watcher``, renewed at every reset)."""
    step, reset = env.step, env.reset

    def watched_step(action):
        out = step(action)
        env.watcher.step()
        return out

    def watched_reset(**kwargs):
        out = reset(**kwargs)
        env.watcher = PieceWatcher(env)
        return out

    env.step, env.reset = watched_step, watched_reset
    return env


def scripted_episode(env, seed: int, blind: bool) -> bool:
    obs, _ = env.reset(seed=seed)
    expert = PuzzleExpert()
    expert.attach_env(env)
    expert.reset()
    if blind:  # carry as if the piece sat centred between the pads: the offset along them is not known
        feel = expert._feel

        def blind_feel() -> None:
            feel()
            expert.in_hand = np.array([expert.in_hand[0], 0.0, expert.in_hand[2]])

        expert._feel = blind_feel
    for _ in range(env.unwrapped.max_steps):
        obs, _, term, trunc, info = env.step(expert.act(obs))
        if term or trunc:
            break
    return bool(info["success"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy", nargs="?", help="a manifest (.json) or expert file (.st) of the puzzle task")
    ap.add_argument("--seeds", default="1000-1019", help="first-last, inclusive")
    ap.add_argument("--scripted", action="store_true", help="run the scripted expert instead of a policy")
    ap.add_argument("--blind", action="store_true", help="with --scripted: ignore the in-hand offset along the pads")
    args = ap.parse_args()
    if not args.scripted and not args.policy:
        ap.error("give a policy file, or --scripted")
    lo, hi = (int(v) for v in args.seeds.split("-"))
    env = watched(make_env("puzzle-insertion"))
    policy = None
    if not args.scripted:
        from consensus_cli.policy.composed import load_policy

        policy = load_policy(args.policy)
    per_piece = {pc: [] for pc in PIECES}
    successes = 0
    for seed in range(lo, hi + 1):
        if policy is None:
            ok = scripted_episode(env, seed, args.blind)
        else:
            ok = run_episode(env, policy, seed)[0].success
        successes += ok
        cells = []
        for pc in PIECES:
            r = env.watcher.rows[pc]
            per_piece[pc].append(r)
            hand = "not lifted" if r["in_hand"] is None else f"in hand y {r['in_hand'][1]:+5.1f}"
            miss = "never came down" if r["miss"] is None else f"miss ({r['miss'][0]:+5.1f}, {r['miss'][1]:+5.1f})"
            cells.append(f"{pc} {hand}, {miss}, {'in' if r['inserted'] else 'out'}")
        print(f"seed {seed}: {'success' if ok else 'failure'} | " + " | ".join(cells))
    env.close()
    n = hi - lo + 1
    print(f"success {successes}/{n}")
    for pc, rows in per_piece.items():
        tried = [r for r in rows if r["in_hand"] is not None and r["miss"] is not None]
        if len(tried) < 2:
            print(f"{pc}: fewer than two attempts")
            continue
        miss = np.array([math.hypot(*r["miss"]) for r in tried])
        offset = np.array([abs(r["in_hand"][1]) for r in tried])
        went_in = np.array([r["inserted"] for r in tried])
        parts = [f"{pc}: {len(tried)} attempts, {int(went_in.sum())} in; mean miss (mm)"]
        for label, sel in (("in", went_in), ("out", ~went_in)):
            if sel.any():
                parts.append(f"{label} {miss[sel].mean():.1f} (in-hand offset {offset[sel].mean():.1f})")
        corr = np.corrcoef(miss, offset)[0, 1] if miss.std() > 0 and offset.std() > 0 else float("nan")
        # the pads lie along the board's y once the piece is turned to its hole: a carry blind to the offset
        # misses by minus the offset there (slope -1), one that corrects for it fully does not miss (slope 0)
        along = np.array([r["in_hand"][1] for r in tried])
        slope = np.polyfit(along, [r["miss"][1] for r in tried], 1)[0] if along.std() > 0 else float("nan")
        print(", ".join(parts) + f"; correlation of miss with |in-hand offset| {corr:+.2f}; "
              f"miss along the pads per mm of in-hand offset {slope:+.2f} (-1: uncorrected, 0: corrected)")


if __name__ == "__main__":
    main()
