"""Adaptive Dimensionality Reduction, offline: map datasets (crash-safe memmaps), collection from
rollouts of the batched world, fitting of PCA / AE / UAE encoders and the data-driven choice between
them. The encoders themselves (what flies) are `uav_ipp_agent.encoders`.

May import uav_ipp_agent, uav_ipp_sim and uav_ipp_train.plots; no other subpackage.
"""
