# RTMDet-tiny (mmdet's rtmdet_tiny_8xb32-300e_coco: CSPNeXt backbone, CSPNeXtPAFPN neck, RTMDetSepBNHead) at
# (deepen, widen) = (0.167, 0.375), 4.87M parameters with one class. With the paper's recipe
# (recipe/paper.yaml); the other sizes inherit this file and change the network only, and `default` (the CPU
# demo) shortens the recipe.
defaults: [recipe@_here_: paper, _self_]
name: rtmdet_tiny
# A local mmdet RTMDet COCO checkpoint (.pth) of this size to start from, its person row as the one class;
# nothing is downloaded.
init_checkpoint: null
# The published COCO weights of this network (a name in orchestration/weights.py): what `scale=paper` starts from.
published_weights: rtmdet_tiny_coco

net:
  _target_: synloc_exp.models.rtmdet.RTMDet
  deepen_factor: 0.167
  widen_factor: 0.375
  num_classes: 1
  neck_channels: null      # null: int(256 * widen_factor), as in every RTMDet size
  num_csp_blocks: null     # CSP blocks per neck layer; null: max(round(3 * deepen_factor), 1), as in every size
  feat_channels: null      # head tower width; null: neck_channels
  stacked_convs: 2
  exp_on_reg: false        # distances regressed raw (RTMDet-tiny, s) or through exp (m, l, x)
  backbone_weights: null   # a local CSPNeXt checkpoint (mmdet keys, `backbone.` prefix ok); never downloaded

module:
  loss:
    _target_: synloc_exp.training.detector.loss.DetectionLoss
    assigner:
      _target_: synloc_exp.training.detector.assigner.TaskAlignedAssigner
      topk: 10
      alpha: 0.5
      beta: 6.0
      center_radius: 2.5     # strides; lets people smaller than a stride-8 cell get positives
    cls_loss: quality_focal  # quality_focal | varifocal
    box_loss: giou           # giou | ciou | diou
    cls_weight: 1.0
    box_weight: 2.0
