"""COMA learning: the PettingZoo `ParallelEnv`, the centralized critic, the learner, the training loop,
evaluation on held-out missions and the paper's experiments.

May import uav_ipp_agent, uav_ipp_sim, uav_ipp_train.adr (experiments fit encoders),
uav_ipp_train.data (train_offline reads episode datasets and bags) and uav_ipp_train.plots.
"""
