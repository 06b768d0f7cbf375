"""Controllers: the ARC law (9)-(18) with projection and robust term, the baselines, the factory."""
