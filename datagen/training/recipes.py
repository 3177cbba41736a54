"""Training presets: the hyper-parameters of the reference's configurations (RuojinCai/ExtremeRotation_code,
configs/{sun360,interiornet,streetlearn}/*_cv_distribution.yaml), as `datagen train` options.

The three configurations give the same values (they differ only in their data paths); what differs
is the recipe (its README): SUN360 and StreetLearn first train on overlapping pairs only
(`*_cv_distribution_overlap.yaml`, same values) and fine-tune on all pairs from that run's epoch 10;
InteriorNet trains on all pairs from the start. `STAGES` records that; docs/training.md gives the
commands.
"""
from __future__ import annotations

from datagen import DatagenError

_REFERENCE = dict(
    epochs=20,               # trainer.epochs
    batch_size=20,           # data.train.batch_size
    image_size=128,          # data.height (the 256-px crops resized to 128)
    lr=5e-4,                 # trainer.opt.lr
    lr_min=5e-6,             # loss_utils.get_opt 'linear': floor 0.01 x lr
    beta1=0.9,               # trainer.opt.beta1
    beta2=0.999,             # trainer.opt.beta2
    weight_decay=0.0,        # trainer.opt.weight_decay
    lr_schedule="reference",  # trainer.opt.scheduler 'linear', stepped per epoch
    step_epoch=10,           # trainer.opt.step_epoch
    seed=100,                # trainer.seed (the reference's train.py never applies it)
    skips=False,             # models.encoder.not_concat: True
    feat_channels=32,        # models.encoder.num_out_layers
    zdim=512,                # models.rotationnet*.zdim
    encoder_pass="separate",  # trainers/rotation_trainer.py: encoder(img1), encoder(img2)
)

PRESETS: dict[str, dict] = {name: dict(_REFERENCE) for name in ("sun360", "interiornet", "streetlearn")}

# The training recipe per preset (the reference's README): the pairs of each stage and its epochs.
STAGES: dict[str, tuple[tuple[str, str], ...]] = {
    "sun360": (("overlap", "epochs 0-10 on large+small pairs"), ("all", "epochs 11-19 on all pairs")),
    "streetlearn": (("overlap", "epochs 0-10 on large+small pairs"), ("all", "epochs 11-19 on all pairs")),
    "interiornet": (("all", "epochs 0-19 on all pairs"),),
}


def preset_options(name: str | None) -> dict:
    """The options of preset `name` ({} for None); DatagenError naming the choices otherwise."""
    if name is None:
        return {}
    if name not in PRESETS:
        raise DatagenError(f"--preset {name!r}: expected one of {', '.join(PRESETS)}")
    return dict(PRESETS[name])
