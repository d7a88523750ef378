"""The network: differentiable warping, the MVSNet / CascadeMVSNet backbones, checkpoints."""
