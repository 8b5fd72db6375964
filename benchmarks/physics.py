"""Physics speed benchmark: `python -m benchmarks.physics [--episodes N] [--seed S]`.

Runs scripted-expert episodes with rendering off and reports the real-time factor (simulated seconds per
CPU second of this process, i.e. on one core) and MuJoCo steps per second. CPU time rather than wall time,
so other processes sharing the machine do not distort the number.
"""

from __future__ import annotations

import argparse
import json
import time


def run(episodes: int = 3, seed: int = 2000, target: str = "bca") -> dict:
    from hardware.sim.env import EnvConfig, NavigationEnv
    from hardware.sim.expert import ScriptedExpert

    env = NavigationEnv(EnvConfig(render=False))
    expert = ScriptedExpert(env)
    sim_s = 0.0
    cpu_s = 0.0
    physics_steps = 0
    for i in range(episodes):
        obs = env.reset(seed=seed + i, target=target, wire="angled")
        expert.reset(target, "angled")
        start = time.process_time()
        while True:
            obs, done, info = env.step(expert.act(obs))
            if done:
                break
        cpu_s += time.process_time() - start
        sim_s += info.time_s
        physics_steps += int(round(info.time_s / env.config.physics_dt_s))
    return {
        "episodes": episodes,
        "simulated_s": round(sim_s, 2),
        "cpu_s": round(cpu_s, 2),
        "real_time_factor": round(sim_s / cpu_s, 2),
        "physics_steps_per_s": round(physics_steps / cpu_s),
        "note": "env.step incl. contact forces and the expert's decisions; rendering off; one core",
    }


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.physics", description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--seed", type=int, default=2000)
    parser.add_argument("--target", default="bca")
    args = parser.parse_args()
    print(json.dumps(run(args.episodes, args.seed, args.target)))


if __name__ == "__main__":
    main()
