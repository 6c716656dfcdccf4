# YOLO26-L, the paper's detector: ultralytics' DetectionModel from its yolo26.yaml at scale l, one class (24.81M
# parameters fused with COCO's 80 classes, the class of RTMDet-m). Needs the optional extra (ultralytics, AGPL-3.0):
# `pip install -e '.[yolo26]'`. Trained with ultralytics' own end-to-end loss, with the paper's recipe
# (recipe/paper.yaml, as every RTMDet). The other sizes inherit this file and change the scale only.
defaults: [recipe@_here_: paper, _self_]
name: yolo26_l
# A local ultralytics COCO checkpoint (.pt, e.g. yolo26l.pt) of this size to start from, its person row as the one
# class; nothing is downloaded. The file is unpickled: name only one you trust.
init_checkpoint: null
# The published COCO weights of this network (a name in orchestration/weights.py): what `scale=paper` starts from.
published_weights: yolo26l_coco

net:
  _target_: synloc_exp.models.yolo26.YOLO26
  scale: l                 # n, s, m, l, x: ultralytics' yolo26<scale>.yaml
  num_classes: 1
  branch: one2many         # the head decoded at inference (ultralytics' default, with NMS); one2one: NMS-free

module:
  loss:
    _target_: synloc_exp.training.detector.yolo26_loss.YOLO26Loss
    box: 7.5                 # ultralytics' loss gains (its defaults)
    cls: 0.5
    dfl: 1.5
