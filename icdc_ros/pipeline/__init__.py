"""The online graph of the main job as a library: the paper's pipeline as ROS 2 nodes in ONE process,
ONE executor, and the main job around it. No module here imports ROS (docs/design.md §2): ``online`` runs the
graph around a node wiring handed in, ``icdc_ros.nodes.online_graph.run_online_graph`` is that run with
its nodes, and the launch scripts compose the two.

    bag_player (training places, refined poses) → depth_renderer (NeRF blocks) →
    correspondence_generator (dataset + /correspondences/pairs) → extractor_trainer (R2D2 from the
    official weights, /extractor/checkpoint) ;  query_player_<k> (the test place's query trajectory,
    remapped to /query) → localizer (follows the checkpoints).

Timeline (one executor = one callback at a time; the extractor_trainer blocks it for a whole step):

1. setup, before any node (``inputs``, ``query_map``): inputs checked (InputError), the poses files
   merged into one (the player takes one ``poses_file``; frame identities are unique across places), the
   localizer's reference map of the test place built with the official R2D2 (``map_every``-th frame of
   ``map_bags``, ``map_poses`` held fixed) and saved under ``localization/map``;
2. stream (``coordinator``): the training player plays every training bag as fast as the renderer keeps
   up; each frame is rendered, goes to the generator, pairs are written; meanwhile query round 0
   (official weights) is replayed and localized, interleaved in the same executor. Ends when the player
   is done, every posed frame was rendered and reached the generator (the generator is then flushed),
   and round 0 is localized;
3. train: the trainer is created now (it reads the finished dataset) and steps; at each checkpoint
   it is paused, the localizer re-describes its map with the checkpoint (worker thread) and swaps,
   then query round k is replayed and localized with that network, then training resumes. A final
   checkpoint at ``train_steps`` and its round end the graph. Serialising the CPU work this way
   keeps each round on one network, and every stage uses all cores anyway.

Everything is bounded by ``timeout_s`` (the executor is spun in short slices; a running training
step is not interrupted). Outputs under ``out_dir`` (built in a temporary sibling and renamed into place
when the graph ends, ``online``): ``correspondences/`` (dataset), ``checkpoints/latest.pt``,
``localization/`` (``map/``, ``queries.jsonl``, ``summary.json``), ``depth_<traj>.png`` (``report``),
``poses_train.txt``; the returned result (``metrics``) holds per-stage counts, times and losses.
"""
from icdc_ros.pipeline.config import QUERY_NS, QUERY_TOPICS, TRAIN_TOPICS, OnlineConfig
from icdc_ros.pipeline.inputs import check_inputs, merge_poses, nerf_map
from icdc_ros.pipeline.query_map import build_query_map

__all__ = ["OnlineConfig", "TRAIN_TOPICS", "QUERY_TOPICS", "QUERY_NS", "check_inputs", "merge_poses", "nerf_map",
           "build_query_map"]
