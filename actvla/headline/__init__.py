"""The headline comparison (the paper's Table 2 on our policy): its stages, results and plot."""
