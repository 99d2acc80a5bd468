"""Random environment lighting of normal buffers (deferred shading)."""


from __future__ import annotations

from collections.abc import Sequence

import torch
from kornia.augmentation import random_generator as rg
from torch import Tensor, nn

from torchenv.core._checks import check_choice, check_equirect, check_float, compute_dtype
from torchenv.core.mip import pole_aware_pyramid
from torchenv.render.shading import LODS, _check_material, shade

from ._common import refuse_tracing
from .rotation import rotation_from_angles

# --------------------------------------------------------------------------------------------- lighting


class RandomEnvironmentLighting(nn.Module):
    r"""Relight normal buffers with random environments from a bank, each turned by a random yaw.

    For each sample an environment ``k`` (uniformly) and a yaw (degrees, uniform in its range) are drawn by
    kornia's ``PlainUniformGenerator``; the environment is rotated as :class:`RandomEquirectRotation` rotates
    it (``R = R_Y(yaw)``, ``env'(d) = env(R^T d)``) and the normals are shaded by the deferred-shading layer,
    :func:`torchenv.render.shading.shade`, with an orthographic view along ``-Z`` and no background:

    .. math::

        r = v - 2 (v \cdot n) n, \quad v = (0, 0, -1), \qquad
        \text{image} = \text{mask} \cdot \text{env}_k(R^\top r)

    (a mirror; with ``fresnel`` Schlick's term blends in a grey base). The rotation is applied to the view and
    the normals instead of the map (reflection commutes with rotations): nothing is resampled. Unit normals
    are not required; zero normals see through (``r = v``). Gradients flow to the normals and to the bank.

    Args:
        envs: a bank ``(N, C, H, 2H)``, or a list of ``(C, H, 2H)`` / ``(1, C, H, 2H)`` maps (sizes may
            differ, the channel count may not). Kept as buffers (they move with the module).
        yaw: a number ``x`` for ``(-x, x)`` or a ``(min, max)`` range, degrees.
        same_on_batch: one environment and yaw for the whole batch.
        lod, bias: the reflection's level of detail, as in :func:`~torchenv.render.shading.shade`; other than
            ``"none"``, each map's :func:`~torchenv.core.mip.pole_aware_pyramid` is built once, here.
        fresnel, f0: as in :func:`~torchenv.render.shading.shade`.

    ``forward(normals (B, 3, h, w), mask (B, 1, h, w), params=None) -> (images (B, C, h, w), params)``;
    ``params`` holds ``"env_index"`` ``(B,)`` int64 and ``"yaw"`` ``(B,)``; passing it back replays a draw.

    Example:
        >>> _ = torch.manual_seed(0)
        >>> light = RandomEnvironmentLighting(torch.rand(3, 3, 16, 32))
        >>> n = torch.nn.functional.normalize(torch.randn(2, 3, 8, 8), dim=1)
        >>> img, params = light(n, torch.ones(2, 1, 8, 8))
        >>> img.shape, params["env_index"].shape
        (torch.Size([2, 3, 8, 8]), torch.Size([2]))
    """

    def __init__(self, envs: Tensor | Sequence[Tensor], yaw: float | tuple[float, float] = 180.0,
                 same_on_batch: bool = False, lod: str = "none", bias: float = 0.0, fresnel: bool = False,
                 f0: float = 0.04) -> None:
        super().__init__()
        maps = list(envs.unbind(0)) if isinstance(envs, Tensor) and envs.dim() == 4 else list(envs)
        if not maps:
            raise ValueError("envs is empty: give a bank (N, C, H, 2H) or a list of (C, H, 2H) maps")
        self.lod = check_choice(lod, LODS, "lod")
        bias, f0, _ = _check_material(bias, f0, None)
        self.shading = {"bias": bias, "fresnel": bool(fresnel), "f0": f0}
        self.levels: list[int] = []
        for i, env in enumerate(maps):
            env = check_equirect(env if env.dim() == 4 else env.unsqueeze(0), f"envs[{i}]")
            if env.shape[0] != 1:
                raise ValueError(f"envs[{i}] must be one map (C, H, 2H) or (1, C, H, 2H), "
                                 f"got {tuple(env.shape)}")
            if env.shape[1] != maps[0].shape[-3]:
                raise ValueError(f"envs[{i}] has {env.shape[1]} channels, envs[0] has {maps[0].shape[-3]}")
            pyramid = [env] if lod == "none" else pole_aware_pyramid(env)
            for k, level in enumerate(pyramid):
                self.register_buffer(f"env_{i}_{k}", level)
            self.levels.append(len(pyramid))
        self.same_on_batch = same_on_batch
        self._param_generator = rg.PlainUniformGenerator((yaw, "yaw", 0.0, (-360.0, 360.0)),
                                                         ((0.0, 1.0), "env_u", None, None))
        self._params: dict[str, Tensor] = {}

    def envs(self) -> list[list[Tensor]]:
        """The bank: a pyramid (a list of ``(1, C, H, 2H)`` levels, one level for ``lod="none"``) per map."""
        return [[getattr(self, f"env_{i}_{k}") for k in range(n)] for i, n in enumerate(self.levels)]

    def forward_parameters(self, batch: int) -> dict[str, Tensor]:
        params = self._param_generator((batch,), self.same_on_batch)
        count = len(self.levels)
        params["env_index"] = (params.pop("env_u") * count).long().clamp(max=count - 1)
        return params

    def forward(self, normals: Tensor, mask: Tensor, params: dict[str, Tensor] | None = None
                ) -> tuple[Tensor, dict[str, Tensor]]:
        refuse_tracing("RandomEnvironmentLighting", "torchenv.render.shading.ShadePyramid (the bank's maps as inputs)")
        check_float(normals, "normals")
        if normals.dim() != 4 or normals.shape[1] != 3:
            raise ValueError(f"normals must be (B, 3, h, w), got shape {tuple(normals.shape)}")
        b, _, h, w = normals.shape
        if not isinstance(mask, Tensor) or mask.shape != (b, 1, h, w):
            raise ValueError(f"mask must be ({b}, 1, {h}, {w}) like the normals, "
                             f"got {tuple(getattr(mask, 'shape', ()))}")
        params = self.forward_parameters(b) if params is None else params
        self._params = params
        out_dtype = normals.dtype
        idx = params["env_index"].to(normals.device)
        yaw = params["yaw"].to(device=normals.device, dtype=compute_dtype(normals))
        zero = torch.zeros_like(yaw)
        rot_t = rotation_from_angles(yaw, zero, zero).transpose(1, 2)
        # Turn the view and the normals by R^T instead of the map by R: env'(r) = env(R^T r).
        normals = torch.einsum("bij,bjhw->bihw", rot_t, normals.to(yaw.dtype))
        rays = (rot_t @ yaw.new_tensor([0.0, 0.0, -1.0])).view(b, 1, 1, 3).expand(b, h, w, 3)
        envs = self.envs()
        out = normals.new_zeros(b, envs[0][0].shape[1], h, w, dtype=compute_dtype(normals)) if b == 0 else None
        for k in idx.unique().tolist():
            sel = (idx == k).nonzero().squeeze(1)
            val = shade(normals[sel], mask[sel], rays[sel], envs[k], lod=self.lod, background=False,
                        **self.shading)
            out = val.new_zeros(b, *val.shape[1:]) if out is None else out
            out = out.index_copy(0, sel, val)
        return out.to(out_dtype), params
