"""Maps: trajectories from bags, poses.txt IO, covisible matching, triangulation with known poses,
bundle adjustment (pycolmap) and the map quality report; ``icdc refine-map`` is :mod:`.refine`."""
