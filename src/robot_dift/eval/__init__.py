"""Closed-loop evaluation: the rollout loop and `robot-dift eval` (rollout.py), results and the
paper's tables (report.py), rollout videos (video.py), and the scripted-expert oracle policy
(expert_policy.py). `robot_dift.eval.rollout.evaluate` is the Python entry point."""
