"""Inference: from a query's matches to its pose, under a named recipe.

`recipe` holds every test-time choice (`InferenceRecipe`, the named presets `RECIPES`);
`solve` takes a query's per-image match scores to a pose under a recipe (merge, PnP-RANSAC,
keep the best candidate, accept, refine): evaluate.py, localize and training validation
all solve through it. Below it: `merging` (the top-k merges), `pose` (PnP-RANSAC: OpenCV
AP3P, pycolmap's LO-RANSAC, poselib), `refinement` (guided matching), `pruning` (the
second pass on the most matchable query keypoints), `focal` (a query's unknown focal
length), `uncertainty` (how well a pose's inliers pin it down), `coarse` and `second_round` (retrieval without pairs on large maps: the colour
first stage, then the images the first pose sees best) and `database_cache` (the
database side of the network kept per map).
"""
