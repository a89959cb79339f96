PANELS = ("sequential", "ablation", "tiles", "rollout", "decision", "revisit", "ambiguity")
