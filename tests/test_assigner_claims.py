"""The task-aligned assigner's rule for an anchor in the top-k of several boxes, against ultralytics'.

ultralytics' ``TaskAlignedAssigner.select_highest_overlaps`` (8.4.190, the `[yolo26]` extra): a column of the
positive mask with more than one box is replaced by the one-hot of the box of highest overlap in that column,
where the overlap is nonzero only for the boxes the anchor is a candidate of; that box need not have picked the
anchor, and the anchor stays a positive. The reference below is that rule written out per anchor; on a column
of zero overlaps ultralytics takes box 0 (torch's first maximum), this project the first box that picked it.
"""

from __future__ import annotations

import pytest
import torch

from synloc_exp.training.detector.assigner import TaskAlignedAssigner, resolve_claims


def reference(pos: torch.Tensor, ious: torch.Tensor) -> torch.Tensor:
    """The documented rule, one anchor at a time."""
    out = pos.clone()
    batch, _, anchors = pos.shape
    for b in range(batch):
        for a in range(anchors):
            claimers = torch.nonzero(pos[b, :, a]).flatten().tolist()
            if len(claimers) < 2:
                continue
            column = ious[b, :, a]
            winner = int(column.argmax()) if column.max() > 0 else claimers[0]
            out[b, :, a] = False
            out[b, winner, a] = True
    return out


def random_case(generator: torch.Generator, batch=3, boxes=5, anchors=40, zero_columns=True):
    """Top-k picks inside random candidate sets, IoUs in (0.01, 1) on candidates and 0 elsewhere; with
    ``zero_columns`` a few anchors see 0 IoU with every box (an untrained head)."""
    candidate = torch.rand(batch, boxes, anchors, generator=generator) < 0.6
    pos = candidate & (torch.rand(batch, boxes, anchors, generator=generator) < 0.5)
    ious = (0.01 + 0.99 * torch.rand(batch, boxes, anchors, generator=generator)) * candidate
    if zero_columns:
        ious[:, :, torch.rand(anchors, generator=generator) < 0.2] = 0
    return pos, ious


def test_an_anchor_claimed_twice_goes_to_the_box_it_overlaps_most_as_ultralytics():
    generator = torch.Generator().manual_seed(0)
    multi = 0
    for _ in range(50):
        pos, ious = random_case(generator)
        multi += int((pos.sum(1) > 1).sum())
        assert torch.equal(resolve_claims(pos, ious), reference(pos, ious))
    assert multi > 500  # the cases do exercise the rule


def test_the_anchor_stays_a_positive_of_a_box_that_did_not_pick_it():
    """Boxes 0 and 1 pick anchor A (top-1); box 2 picks B but overlaps A's prediction more than they do: A
    goes to box 2 (the old rule, ``best & picked``, made it background)."""
    points = torch.tensor([[10.0, 10.0], [12.0, 10.0]])  # A, B
    strides = torch.tensor([8.0, 8.0])
    pred_boxes = torch.tensor([[[0.0, 0, 20, 20], [2, 0, 22, 20]]])
    # IoU with A's / B's prediction: box 0 and 1: 0.667 / 0.5625 (they pick A); box 2: 0.818 / 1 (it picks B).
    gt_boxes = torch.tensor([[[0.0, 0, 20, 30], [0, -10, 20, 20], [2, 0, 22, 20]]])
    out = TaskAlignedAssigner(topk=1)(
        torch.full((1, 2, 1), 0.5),
        pred_boxes,
        points,
        strides,
        gt_boxes,
        torch.zeros(1, 3, dtype=torch.long),
        torch.ones(1, 3, dtype=torch.bool),
    )
    assert out.fg_mask.tolist() == [[True, True]]
    assert out.gt_index.tolist() == [[2, 2]]
    torch.testing.assert_close(out.target_boxes[0, 0], gt_boxes[0, 2])
    assert (out.target_scores[0, :, 0] > 0).all()


@pytest.mark.extras
def test_resolve_claims_equals_ultralytics_select_highest_overlaps():
    pytest.importorskip("ultralytics")
    from synloc_exp.models.yolo26 import import_ultralytics

    import_ultralytics()
    from ultralytics.utils.tal import TaskAlignedAssigner as UltralyticsAssigner

    theirs = UltralyticsAssigner(topk=10, num_classes=1)
    generator = torch.Generator().manual_seed(1)
    for _ in range(50):
        # Columns of zero overlaps excluded: there ultralytics takes box 0 whether it holds the anchor or not.
        pos, ious = random_case(generator, zero_columns=False)
        _, _, mask = theirs.select_highest_overlaps(pos.to(torch.int8), ious, pos.shape[1], ious.clone())
        assert torch.equal(resolve_claims(pos, ious), mask.bool())
