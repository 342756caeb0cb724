"""AdapTac policy: visuo-tactile diffusion policy with force-guided attention fusion and future-force prediction.

- ``policy.sparse``: sparse 3D convolution in plain PyTorch (MinkowskiEngine semantics; optional spconv backend).
- ``policy.models``: the networks (RISE visual encoder, 3DTacDex tactile GAT, fusion, diffusion heads) assembled in
  ``AdapTacPolicy``, plus EMA and the dataset/model batch contract.
- ``policy.config``: model configs for AdapTac, the baselines (RISE, 3DTacDex-P, FoAR) and the paper's ablations.

Heavy modules are imported lazily: ``import policy`` stays cheap for tools that only need the config.
"""

from policy.config import VARIANTS, PolicyConfig, paper_label, policy_config

__all__ = ["VARIANTS", "PolicyConfig", "paper_label", "policy_config"]
