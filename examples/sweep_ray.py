"""A paired sweep on Ray: the bundled MT10 policy, two tasks, three selectors, then the report.

Needs the extra: pip install 'geoaac-gym[ray]'. Here it starts a private local Ray of two
workers on 127.0.0.1; on a cluster (``ray start --head`` on one machine, ``ray start
--address=HEAD:6379`` on the others) set ``RAY_ADDRESS=HEAD:6379`` (or pass
``ray_address=...``; ``geoaac-gym sweep --backend ray --ray-address HEAD:6379``): a custom
checkpoint is shipped to the workers through Ray's object store. Interrupt it and run it again: it resumes from runs/example-ray/episodes.jsonl.
Run: MUJOCO_GL=egl .venv/bin/python examples/sweep_ray.py
"""

from geoaac_gym.harness.report import format_summary, write_report
from geoaac_gym.harness.sweep import SweepSpec, run_sweep

spec = SweepSpec(
    policy="metaworld-mt10",
    tasks=["metaworld/reach-v3", "metaworld/drawer-close-v3"],
    selectors=["fixed-4", "fixed-16", "geoaac"],
    episodes=6,
    seed=1000,
)
episodes = run_sweep(spec, "runs/example-ray", backend="ray", workers=2)
print(format_summary(episodes))
print("report:", write_report("runs/example-ray")["report"])
