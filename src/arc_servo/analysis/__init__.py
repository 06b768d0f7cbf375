"""After the run: metrics, loop statistics, figures, side-by-side comparison, the baseline study, Monte Carlo."""
