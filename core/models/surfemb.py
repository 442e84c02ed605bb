"""SurfEmb-compatible correspondence networks (query U-Net and per-object SIREN key models).

Parameter names and shapes match the public SurfEmb / EpiSurfEmb PyTorch
Lightning checkpoints (``state_dict`` keys under ``cnn.`` and ``mlps.``), so
those load as they are (see :mod:`core.models.checkpoint`).

Query model (:class:`ResNetUNet`): a torchvision-style ResNet-18 encoder
(``base_model.*``, fc included though unused) whose stages are also exposed
as ``layer0`` (conv1, bn1, relu) and ``layer1`` (maxpool, layer1) ..
``layer4`` — the *same* modules, so both key sets exist in the state dict and
share storage — and one U-Net decoder per object (``decoder{i}_*``; one shared
``decoder0_*`` without separate decoders). Decoder: 1x1 conv + ReLU on each
encoder stage, bilinear x2 upsampling (align_corners=True), concatenation with
the next shallower stage and 3x3 conv + ReLU (``conv_up3`` .. ``conv_up0``), a
last upsampling to the input size, ``conv_original_size`` (3x3 + ReLU) and the
1x1 ``conv_last`` with ``1 + emb_dim`` channels: channel 0 = mask logits,
channels 1..E = queries.

Key model (:class:`Siren`): 3 -> hidden (sine) -> hidden x ``layers`` (sine)
-> E (linear), sine activations ``sin(30 * (W x + b))``, applied to surface
points normalised by the mesh's bounding sphere (``(p - centre) / radius``).

Inference (:class:`SurfEmbModel`): RGB in [0, 1] normalised with the ImageNet
mean / std, the 4-rotation ensemble (outputs on the crop rotated by 0, 90,
180, 270 degrees, rotated back and averaged), crops of any resolution (the
network takes sizes that are multiples of 32; other sizes are resized to the
nearest multiple and the outputs resized back bilinearly).

Object ids: SurfEmb's object index ``i`` is the dataset's ``i``-th object id in
sorted order (:func:`default_object_map`); pass ``obj_ids`` to override.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from core.data.crops import CropView
from core.errors import DataError
from core.kernels.blas import serial_blas
from core.models.base import ModelOutput

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
SIREN_OMEGA = 30.0


# --------------------------------------------------------------------------- key model


class SineLayer(nn.Module):
    """``sin(omega * (W x + b))``; weights initialised as in SIREN.

    Args:
        first: first layer (init U(-1/in, 1/in)); others U(-sqrt(6/in)/omega, +).
    """

    def __init__(self, n_in: int, n_out: int, first: bool = False, omega: float = SIREN_OMEGA):
        super().__init__()
        self.omega = omega
        self.linear = nn.Linear(n_in, n_out)
        with torch.no_grad():
            bound = 1.0 / n_in if first else math.sqrt(6.0 / n_in) / omega
            self.linear.weight.uniform_(-bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sin(self.omega * self.linear(x))


class Siren(nn.Module):
    """SIREN MLP: 3 -> hidden -> hidden x ``layers`` -> ``out`` (last layer linear).

    Module names match SurfEmb: ``net.0 .. net.{layers}`` are :class:`SineLayer`
    (``.linear``), ``net.{layers + 1}`` the final ``nn.Linear``.
    """

    def __init__(self, n_in: int, hidden: int, layers: int, n_out: int):
        super().__init__()
        mods: list[nn.Module] = [SineLayer(n_in, hidden, first=True)]
        mods += [SineLayer(hidden, hidden) for _ in range(layers)]
        last = nn.Linear(hidden, n_out)
        with torch.no_grad():
            bound = math.sqrt(6.0 / hidden) / SIREN_OMEGA
            last.weight.uniform_(-bound, bound)
        mods.append(last)
        self.net = nn.Sequential(*mods)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Keys (N, n_out) of points (N, n_in). Without autograd (inference), in blocks of
        :data:`SIREN_BLOCK` points with each layer's scaling and sine in place: the (block,
        hidden) activations stay in cache (~3x faster on the CPU than whole (65,536, 128)
        tensors written to memory by every operation; the same numbers, tested: a last block
        of under 64 points joins the one before, since the CPU's matrix product rounds
        differently for a handful of rows)."""
        if torch.is_grad_enabled():
            return self.net(x)
        *layers, last = self.net
        starts = list(range(0, len(x), SIREN_BLOCK)) or [0]
        if len(starts) > 1 and len(x) - starts[-1] < 64:
            starts.pop()

        def blocks() -> list[torch.Tensor]:
            out = []
            for a, b in zip(starts, starts[1:] + [len(x)], strict=True):
                h = x[a:b]
                for layer in layers:
                    h = layer.linear(h).mul_(layer.omega).sin_()
                out.append(last(h))
            return out

        out = serial_blas(x.device, blocks)  # the same keys on any thread count
        return torch.cat(out) if len(out) != 1 else out[0]


SIREN_BLOCK = 2048
"""Points per block of :meth:`Siren.forward` at inference (1 MB of float32 activations at
128 hidden features)."""


def bounding_sphere(mesh) -> tuple[np.ndarray, float]:
    """The mesh's (minimum) bounding sphere: centre (3,) and radius, mm (object frame)."""
    prim = mesh.bounding_sphere.primitive
    return np.asarray(prim.center, dtype=np.float64), float(prim.radius)


def default_object_map(dataset) -> list[int]:
    """SurfEmb's object index -> dataset object id: the dataset's ids in sorted order."""
    return sorted(int(o) for o in dataset.obj_ids)


class ObjectMap:
    """Object ids <-> network object indices, with each object's key normalisation.

    Args:
        obj_ids: the dataset object id of network index ``i`` at position ``i``.
        centres: (n, 3) bounding-sphere centres, mm; radii: (n,) radii, mm.
    """

    def __init__(self, obj_ids: list[int], centres: np.ndarray, radii: np.ndarray):
        self.obj_ids = [int(o) for o in obj_ids]
        if len(set(self.obj_ids)) != len(self.obj_ids):
            raise DataError(f"object ids must be distinct, got {self.obj_ids}")
        self.centres = torch.as_tensor(np.asarray(centres), dtype=torch.float32).reshape(-1, 3)
        self.radii = torch.as_tensor(np.asarray(radii), dtype=torch.float32).reshape(-1)
        if len(self.centres) != len(self.obj_ids) or len(self.radii) != len(self.obj_ids):
            raise DataError("object map: one centre and one radius per object id needed")

    @classmethod
    def from_dataset(cls, dataset, obj_ids: list[int] | None = None) -> ObjectMap:
        """Bounding spheres of ``obj_ids`` (default: :func:`default_object_map`)."""
        ids = default_object_map(dataset) if obj_ids is None else [int(o) for o in obj_ids]
        spheres = [bounding_sphere(dataset.mesh(o)) for o in ids]
        return cls(ids, np.stack([c for c, _ in spheres]), np.array([r for _, r in spheres]))

    def index(self, obj_id: int) -> int:
        try:
            return self.obj_ids.index(int(obj_id))
        except ValueError:
            raise DataError(
                f"the model knows no object {obj_id} (its objects: "
                f"{', '.join(map(str, self.obj_ids))})"
            ) from None

    def normalise(self, i: int, points_obj: torch.Tensor) -> torch.Tensor:
        """(N, 3) mm -> (N, 3) float32 in the unit bounding sphere of object index ``i``."""
        c = self.centres[i].to(points_obj.device)
        return (points_obj.float() - c) / self.radii[i].to(points_obj.device)


# --------------------------------------------------------------------------- image helpers


def crops_to_tensor(views: list[CropView]) -> torch.Tensor:
    """(V, 3, r, r) float32 RGB in [0, 1] from crops (all the same size)."""
    if not views:
        raise DataError("no crops given")
    sizes = {v.rgb.shape for v in views}
    if len(sizes) != 1:
        raise DataError(f"all crops must have the same size, got {sorted(sizes)}")
    (shape,) = sizes
    if len(shape) != 3 or shape[0] != shape[1] or shape[2] != 3:
        raise DataError(f"crops must be (r, r, 3) RGB images, got shape {shape}")
    rgb = torch.from_numpy(np.stack([np.ascontiguousarray(v.rgb) for v in views]))
    return rgb.permute(0, 3, 1, 2).float() / 255.0


def imagenet_normalise(rgb: torch.Tensor) -> torch.Tensor:
    """(B, 3, H, W) RGB in [0, 1] -> ImageNet-normalised."""
    mean = torch.tensor(IMAGENET_MEAN, device=rgb.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=rgb.device).view(1, 3, 1, 1)
    return (rgb - mean) / std


def rotation_ensemble(fn, x: torch.Tensor) -> torch.Tensor:
    """Mean of ``rot^-k(fn(rot^k(x)))`` over k = 0..3 (90-degree rotations of the H, W axes).

    Args:
        fn: maps (B, C, H, W) -> (B, C', H, W) (H == W).
        x: (B, C, H, W).
    """
    out = None
    for k in range(4):
        y = torch.rot90(fn(torch.rot90(x, k, dims=(2, 3))), -k, dims=(2, 3))
        out = y if out is None else out + y
    return out / 4.0


def resize_maps(x: torch.Tensor, size: int) -> torch.Tensor:
    """Bilinear resize of (B, C, h, w) maps to (B, C, size, size) (identity if equal)."""
    if x.shape[-1] == size and x.shape[-2] == size:
        return x
    return F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False)


def resize_images(rgb: torch.Tensor, size: int) -> torch.Tensor:
    """Resize (B, 3, r, r) images to ``size``: area averaging down, bilinear up."""
    if rgb.shape[-1] == size:
        return rgb
    if rgb.shape[-1] > size:
        return F.interpolate(rgb, size=(size, size), mode="area")
    return F.interpolate(rgb, size=(size, size), mode="bilinear", align_corners=False)


# --------------------------------------------------------------------------- ResNet-18


class BasicBlock(nn.Module):
    """ResNet basic block (two 3x3 convs) with torchvision's parameter names."""

    def __init__(self, n_in: int, n_out: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(n_in, n_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(n_out)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(n_out, n_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(n_out)
        self.downsample = None
        if stride != 1 or n_in != n_out:
            self.downsample = nn.Sequential(
                nn.Conv2d(n_in, n_out, 1, stride, bias=False), nn.BatchNorm2d(n_out)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        skip = x if self.downsample is None else self.downsample(x)
        return self.relu(y + skip)


class ResNet18(nn.Module):
    """ResNet-18 with torchvision's module names (``conv1``, ``bn1``, ``layer1..4``, ``fc``)."""

    def __init__(self, n_classes: int = 1000):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        widths = (64, 128, 256, 512)
        n_in = 64
        for i, w in enumerate(widths):
            stride = 1 if i == 0 else 2
            setattr(
                self, f"layer{i + 1}", nn.Sequential(BasicBlock(n_in, w, stride), BasicBlock(w, w))
            )
            n_in = w
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(512, n_classes)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.fc(torch.flatten(self.avgpool(x), 1))


# --------------------------------------------------------------------------- query U-Net


def _conv_relu(n_in: int, n_out: int, k: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(n_in, n_out, k, padding=k // 2), nn.ReLU(inplace=True))


# decoder part name -> (in, out, kernel); "conv_last" is added separately (no ReLU)
_DECODER_PARTS = {
    "layer0_1x1": (64, 64, 1),
    "layer1_1x1": (64, 64, 1),
    "layer2_1x1": (128, 128, 1),
    "layer3_1x1": (256, 256, 1),
    "layer4_1x1": (512, 512, 1),
    "conv_up3": (512 + 256, 512, 3),
    "conv_up2": (512 + 128, 256, 3),
    "conv_up1": (256 + 64, 256, 3),
    "conv_up0": (256 + 64, 128, 3),
    "conv_original_size": (128, 64, 3),
}


class ResNetUNet(nn.Module):
    """SurfEmb's query network: ResNet-18 encoder, ``n_decoders`` U-Net decoders.

    ``layer0`` .. ``layer4`` are views of ``base_model``'s modules (shared parameters),
    so the state dict holds both ``base_model.*`` and ``layer*.*`` keys.

    Input (B, 3, H, W) normalised RGB with H, W multiples of 32; output
    (B, n_class, H, W).
    """

    def __init__(self, n_class: int, n_decoders: int = 1, feat_preultimate: int = 64):
        super().__init__()
        if feat_preultimate != 64:
            raise DataError("ResNetUNet: only feat_preultimate=64 is supported")
        self.n_decoders = int(n_decoders)
        self.base_model = ResNet18()
        b = self.base_model
        self.layer0 = nn.Sequential(b.conv1, b.bn1, b.relu)
        self.layer1 = nn.Sequential(b.maxpool, b.layer1)
        self.layer2 = b.layer2
        self.layer3 = b.layer3
        self.layer4 = b.layer4
        for i in range(self.n_decoders):
            for part, (n_in, n_out, k) in _DECODER_PARTS.items():
                setattr(self, f"decoder{i}_{part}", _conv_relu(n_in, n_out, k))
            setattr(self, f"decoder{i}_conv_last", nn.Conv2d(feat_preultimate, n_class, 1))

    def _part(self, i: int, name: str) -> nn.Module:
        return getattr(self, f"decoder{i}_{name}")

    @staticmethod
    def _up(x: torch.Tensor) -> torch.Tensor:
        return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)

    def encode(self, x: torch.Tensor) -> list[torch.Tensor]:
        """The five encoder stages at 1/2, 1/4, 1/8, 1/16, 1/32 of the input size."""
        feats = [self.layer0(x)]
        for layer in (self.layer1, self.layer2, self.layer3, self.layer4):
            feats.append(layer(feats[-1]))
        return feats

    def decode(self, feats: list[torch.Tensor], i: int) -> torch.Tensor:
        """Decoder ``i`` on encoder stages ``feats`` -> (B, n_class, H, W)."""
        x = self._up(self._part(i, "layer4_1x1")(feats[4]))
        for level in (3, 2, 1, 0):
            skip = self._part(i, f"layer{level}_1x1")(feats[level])
            x = self._part(i, f"conv_up{level}")(torch.cat([x, skip], dim=1))
            x = self._up(x)
        return self._part(i, "conv_last")(self._part(i, "conv_original_size")(x))

    def forward(self, x: torch.Tensor, decoder: int = 0) -> torch.Tensor:
        if x.shape[-1] % 32 or x.shape[-2] % 32:
            raise DataError(f"ResNetUNet input size must be a multiple of 32, got {x.shape[-2:]}")
        if not 0 <= decoder < self.n_decoders:
            raise DataError(f"no decoder {decoder} (the network has {self.n_decoders})")
        return self.decode(self.encode(x), decoder)


# --------------------------------------------------------------------------- model


SURFEMB_HPARAMS = (
    "n_objs",
    "emb_dim",
    "mlp_hidden_features",
    "mlp_hidden_layers",
    "separate_decoders",
)


class SurfEmbModel(nn.Module):
    """SurfEmb's correspondence model (a :class:`CorrespondenceModel`).

    Args:
        n_objs: number of objects; emb_dim: E; mlp_hidden_features / mlp_hidden_layers:
            SIREN width and number of hidden-to-hidden layers; separate_decoders: one
            decoder per object (else one shared decoder).
        objects: object ids of the network indices with their bounding spheres
            (``None``: set later with :meth:`set_objects`; needed by ``infer`` / ``keys``).
        rot_ensemble: average outputs over the 4 90-degree rotations (SurfEmb's inference).
        batch: crops per CNN forward pass at inference (1: a crop's outputs are the same bit
            for bit whichever crops it comes with; larger batches round differently, ~4e-6,
            and may be faster on a GPU).
    """

    name = "surfemb"
    reads_gt = False

    def __init__(
        self,
        n_objs: int,
        emb_dim: int = 12,
        mlp_hidden_features: int = 256,
        mlp_hidden_layers: int = 2,
        separate_decoders: bool = True,
        objects: ObjectMap | None = None,
        rot_ensemble: bool = True,
        batch: int = 1,
    ):
        super().__init__()
        self.hparams = {
            "n_objs": int(n_objs),
            "emb_dim": int(emb_dim),
            "mlp_hidden_features": int(mlp_hidden_features),
            "mlp_hidden_layers": int(mlp_hidden_layers),
            "separate_decoders": bool(separate_decoders),
        }
        self.emb_dim = int(emb_dim)
        self.separate_decoders = bool(separate_decoders)
        self.rot_ensemble = rot_ensemble
        self.batch = batch
        self.cnn = ResNetUNet(1 + emb_dim, n_decoders=n_objs if separate_decoders else 1)
        self.mlps = nn.ModuleList(
            [Siren(3, mlp_hidden_features, mlp_hidden_layers, emb_dim) for _ in range(n_objs)]
        )
        self.objects: ObjectMap | None = None
        if objects is not None:
            self.set_objects(objects)
        self.eval()

    def set_objects(self, objects: ObjectMap) -> None:
        if len(objects.obj_ids) != self.hparams["n_objs"]:
            raise DataError(
                f"the SurfEmb model has {self.hparams['n_objs']} objects but "
                f"{len(objects.obj_ids)} object ids were given"
            )
        self.objects = objects

    def _index(self, obj_id: int) -> int:
        if self.objects is None:
            raise DataError("the SurfEmb model has no object-id mapping (set_objects)")
        return self.objects.index(obj_id)

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def query_maps(self, x: torch.Tensor, i: int) -> torch.Tensor:
        """(B, 3, H, W) normalised RGB -> (B, 1 + E, H, W) for object index ``i`` (no ensemble)."""
        return self.cnn(x, i if self.separate_decoders else 0)

    @torch.no_grad()
    def infer(self, views: list[CropView], obj_id: int) -> ModelOutput:
        """Mask logits (V, r, r) and queries (V, r, r, E) for crops of ``obj_id``."""
        i = self._index(obj_id)
        rgb = crops_to_tensor(views).to(self.device)
        r = rgb.shape[-1]
        size = max(32, int(round(r / 32)) * 32)
        x = imagenet_normalise(resize_images(rgb, size))
        outs = []
        for s in range(0, len(x), self.batch):
            xb = x[s : s + self.batch]
            if self.rot_ensemble:
                outs.append(rotation_ensemble(lambda t: self.query_maps(t, i), xb))
            else:
                outs.append(self.query_maps(xb, i))
        out = resize_maps(torch.cat(outs), r).float()
        return ModelOutput(
            mask_logits=out[:, 0].contiguous(), queries=out[:, 1:].permute(0, 2, 3, 1).contiguous()
        )

    @torch.no_grad()
    def keys(self, obj_id: int, points_obj: torch.Tensor) -> torch.Tensor:
        """Keys (N, E) float32 for surface points (N, 3) of ``obj_id``, object frame, mm."""
        i = self._index(obj_id)
        pts = torch.as_tensor(points_obj).to(self.device)
        out = [self.mlps[i](self.objects.normalise(i, p)) for p in pts.split(65536)]
        return torch.cat(out).float()

    def lightning_dict(self) -> dict:
        """A Lightning-style checkpoint dict: ``state_dict`` and ``hyper_parameters``."""
        return {
            "state_dict": {k: v.detach().cpu().clone() for k, v in self.state_dict().items()},
            "hyper_parameters": dict(self.hparams),
        }
