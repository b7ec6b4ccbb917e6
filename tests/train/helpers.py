"""What the tests of gmonet_jax.train share: a two-pair batch of preset ``test`` and a run's step stream."""

from __future__ import annotations

from gmonet_jax import train
from gmonet_jax.config import get_config
from gmonet_jax.data.loader import make_batch, stack_batches
from gmonet_jax.data.sources import ThreeDMatchSource
from gmonet_jax.train import loop


def batch_of_two_config():
    """Preset ``test`` with batch_size 2: the data-parallel and the NaN-guard tests share its compiled step."""
    cfg = get_config("test")
    return cfg.replace(train=cfg.train.replace(batch_size=2))


def two_pair_batch(root, cfg):
    src = ThreeDMatchSource(root, "train")
    ladder = ((cfg.data.point_limit, cfg.data.point_limit, cfg.data.point_limit),)  # one class: same budget
    bs = [make_batch(src[i], cfg.data, training=False, ladder=ladder) for i in range(2)]
    return bs, stack_batches(bs)


class Repeat:
    """``n`` pairs of a source, cycling through its pairs (the batches are replaced by the test anyway)."""

    def __init__(self, source, n: int):
        self.source, self.n = source, n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int):
        return self.source[i % len(self.source)]

    def describe(self, i: int) -> dict:
        return {"index": i}


def class_grouping_run(root, pattern: list[str], monkeypatch):
    """A training run's step stream (no training) for train.grouping 'class', B = 2: the pair at position i of
    epoch e has the size class ``pattern[e][i]`` (one of "SMLX", a four-class ladder) and a tag in its points."""
    from gmonet_jax.data import loader as loader_mod
    from gmonet_jax.data.loader import PairLoader, repad_batch
    from tests.data.test_loader import _two_class_batches

    cfg, sample, (small, _) = _two_class_batches(root)
    ladder = tuple(tuple(k * n for n in small) for k in (1, 2, 3, 4))
    base = make_batch(sample, cfg, training=False, ladder=ladder)
    by_class = {c: repad_batch(base, cls + (cls[-1], base.budget()[-1]), cfg.fine_level)
                for c, cls in zip("SMLX", ladder, strict=True)}
    order = {}

    def tagged(sample, cfg, *, training, seed, epoch, ladder, position=None):
        index = sample.meta["index"]
        if epoch not in order:
            order[epoch] = list(loader_mod.epoch_order(len(pattern[0]), seed, epoch, True))
        b = by_class[pattern[epoch][order[epoch].index(index)]]
        first = b.points[0].copy()
        first[..., 0, 0] = 1000 * epoch + index
        return b._replace(points=(first, *b.points[1:]))

    monkeypatch.setattr(loader_mod, "make_batch", tagged)
    full = get_config("test")
    full = full.replace(data=cfg, train=full.train.replace(batch_size=2, grouping="class", epochs=len(pattern)))
    source = Repeat(ThreeDMatchSource(root, "train"), len(pattern[0]))
    return loop._Run(cfg=full, workdir=None, loader=PairLoader(source, cfg, training=True, seed=0, num_workers=0,
                                                                ladder=ladder),
                     val_loader=None, ladder=ladder, mesh=None, ckpt=None, state=None, steps_per_epoch=0,
                     rows=(0, 2), primary=True, options=train.RunOptions(progress=False, log=lambda *_: None),
                     history={"best": None},
                     grouping=train.ClassGrouping(2, ladder, cfg.fine_level))
