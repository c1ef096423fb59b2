"""Adapters for real models and data (docs/adapters.md):

* ``adapters.dinov2``: a DINOv2 ViT encoder in Flax NNX, loaded from the official PyTorch
  state_dict layout (``.safetensors`` read by ``adapters.safetensors_io``, ``.pth`` via torch),
  wrapped to fill the visual tokenizer's encoder contract;
* ``adapters.external_policy``: an external, host-side policy (e.g. openpi's pi0 behind a
  policy server) filling the ``models.policy.Policy`` protocol;
* ``data.lerobot`` (in the data package): LeRobot v2 datasets -> our trajectory shards.

Submodules are imported on use (none of them is needed by the rest of the package).
"""
