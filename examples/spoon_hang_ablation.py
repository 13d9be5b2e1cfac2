"""Does the spoon's placement need to know where the head hangs? Run the scripted expert to the moment it
has squeezed the reoriented spoon again, then finish the episode twice from the same seed: once feeling
where the head hangs (what the tactile band shows), once carrying as if the head hung straight under the
TCP (what a policy blind to the in-hand pose would do). Prints both success counts.

    python examples/spoon_hang_ablation.py --seeds 0-29
"""

import argparse

import numpy as np

from consensus_cli.sim import make_env
from consensus_cli.sim.tasks.spoon_reorientation import SpoonExpert


def finish(env, seed: int, feel: bool) -> bool | None:
    """Success of one episode; None when the expert did not reach the carry (it dropped the spoon)."""
    obs, _ = env.reset(seed=seed)
    expert = SpoonExpert()
    expert.attach_env(env)
    expert.reset()
    for _ in range(env.max_steps):
        obs, _, term, trunc, info = env.step(expert.act(obs))
        if term or trunc:
            return None
        if expert.phase == "carry":
            break
    if not feel:
        straight_down = np.array([0.0, 0.0, expert.hang[2]])
        expert._feel = lambda: setattr(expert, "hang", straight_down)
        expert._feel()
    while True:
        obs, _, term, trunc, info = env.step(expert.act(obs))
        if term or trunc or expert.phase == "done":
            return bool(info["success"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-29", help="first-last, inclusive")
    args = ap.parse_args()
    lo, hi = (int(v) for v in args.seeds.split("-"))
    env = make_env("spoon-reorientation")
    counts = {True: [0, 0], False: [0, 0]}
    for seed in range(lo, hi + 1):
        for feel in (True, False):
            ok = finish(env, seed, feel)
            if ok is not None:
                counts[feel][0] += ok
                counts[feel][1] += 1
    env.close()
    for feel, (ok, n) in counts.items():
        print(f"{'feeling the hang' if feel else 'head assumed under the TCP'}: {ok}/{n} spoons in the cup")


if __name__ == "__main__":
    main()
