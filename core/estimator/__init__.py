"""The estimator, stage by stage (Figure 1): the problem, stages 1-3 (sampling), 4
(triplets), 5 (scoring), 6 (refinement), the single-view method and the refinements of
single-view estimates; :func:`core.estimator.estimate.estimate_pose` runs them in order."""
