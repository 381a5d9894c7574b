"""uav_ipp_train: the teacher. Nothing here flies; a UAV installs uav_ipp_agent alone.

One subpackage per job (each __init__ says what it holds and what it may import):

- `learning/`  COMA: PettingZoo env, critic, learner, training loop, evaluation, experiments (CLIs
               train, evaluate, experiments, train_offline)
- `adr/`       Adaptive Dimensionality Reduction: map datasets, encoder fitting and selection (CLIs
               collect_maps, fit_encoder, select_encoder)
- `data/`      bags and datasets: rosbag2 I/O, recorder, player, bag analysis, transitions rebuilt from
               bags, episode datasets, collector node (record, play, analyze, collector)
- `bringup/`   running a whole graph: launcher, run report; the launch file is `launch/mission.launch.py`
               at the package root, as ROS expects (mission)
- `plots.py`   figures shared by every job
- `cli_args.py` argparse value types shared by every command line (a bad number is refused at parse time)

The simulator that training and evaluation step is `uav_ipp_sim.batched_world`, its team policies
`uav_ipp_sim.team_policies`. Imports: anything here may import uav_ipp_sim, uav_ipp_agent and
uav_ipp_msgs; between the subpackages, learning -> adr, data; bringup -> data; adr and data import no
other subpackage (tests/test_packages.py). Module names: `*_cli.py` is an executable, `*_node.py` a
ROS node executable, everything else a library.
"""
