"""dreamsteer_jax: deployment-time policy steering with latent world models, in JAX.

Importing the package sets one XLA flag on CPU before JAX starts its backend: with jax 0.10.x,
MJX runs about 400x too slowly on CPU without ``--xla_cpu_use_fusion_emitters=false``
(measured; see docs/install.md). The flag is harmless on GPU and on jax 0.11.
"""

import os as _os

_FLAG = "--xla_cpu_use_fusion_emitters=false"
if _FLAG.split("=")[0] not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()

__version__ = "0.1.0"
