"""Models. ``ModelParams`` binds an NNX module's static graph to its state so that pure
functions can take ``params`` as one pytree argument (the graph travels as static aux data):

    params = ModelParams.of(module)            # nnx.split once
    jax.jit(lambda p, x: p.merge()(x))(params, x)
"""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import numpy as np
from flax import nnx


@flax.struct.dataclass
class ModelParams:
    """(graphdef, state) of an NNX module as a pytree whose only leaves are the state's arrays."""

    graphdef: Any = flax.struct.field(pytree_node=False)
    state: nnx.State

    @classmethod
    def of(cls, module: nnx.Module) -> "ModelParams":
        graphdef, state = nnx.split(module)
        return cls(graphdef=graphdef, state=state)

    def merge(self) -> nnx.Module:
        return nnx.merge(self.graphdef, self.state)

    def num_params(self) -> int:
        """Scalar count of the ``nnx.Param`` entries."""
        return int(sum(np.prod(np.shape(x)) for x in jax.tree.leaves(nnx.filter_state(self.state, nnx.Param))))


class FunctionalModel:
    """Base of the functional wrappers whose methods take the module state as ``params``.

    Subclasses set ``module_cls`` (an NNX module built as ``module_cls(cfg, rngs=...)``):
    ``wrapper = Sub(cfg); params = wrapper.init(rng)`` or ``wrapper, params = Sub.from_model(m)``;
    ``wrapper.model(params)`` merges inside jitted code.
    """

    module_cls: type

    def __init__(self, cfg, graphdef=None):
        self.cfg = cfg
        if graphdef is None:
            graphdef, _ = nnx.split(nnx.eval_shape(lambda: self.module_cls(cfg, rngs=nnx.Rngs(0))))
        self.graphdef = graphdef

    @classmethod
    def from_model(cls, model: nnx.Module):
        graphdef, params = nnx.split(model)
        return cls(model.cfg, graphdef), params

    def init(self, rng: jax.Array) -> nnx.State:
        return nnx.split(self.module_cls(self.cfg, rngs=nnx.Rngs(rng)))[1]

    def model(self, params: nnx.State) -> nnx.Module:
        return nnx.merge(self.graphdef, params)
