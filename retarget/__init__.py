"""retarget: operator-hand trackers, the LEAP hand kinematic model (`retarget.hand_model`) and the retargeting optimizers."""
