"""dreamsteer_jax: deployment-time policy steering with latent world models, in JAX.

Importing the package sets one XLA flag before JAX starts its backend, on jaxlib < 0.11 only:
jax 0.10.x runs MJX about 400x too slowly on CPU without ``--xla_cpu_use_fusion_emitters=false``
(measured; see docs/install.md), and jaxlib 0.11 aborts on that flag as unknown.
"""

import os as _os
from importlib import metadata as _metadata


def _set_xla_flags() -> None:
    try:
        major, minor = (int(p) for p in _metadata.version("jaxlib").split(".")[:2])
    except (_metadata.PackageNotFoundError, ValueError):
        return
    flag = "--xla_cpu_use_fusion_emitters=false"
    flags = _os.environ.get("XLA_FLAGS", "")
    if (major, minor) < (0, 11) and flag.split("=")[0] not in flags:
        _os.environ["XLA_FLAGS"] = f"{flags} {flag}".strip()


_set_xla_flags()
__version__ = "0.1.0"
