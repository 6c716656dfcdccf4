# YOLO26-M: ultralytics' yolo26.yaml at scale m (20.41M parameters fused with COCO's 80 classes), with YOLO26-L's
# recipe (yolo26_l.yaml). Needs the optional extra (ultralytics, AGPL-3.0): `pip install -e '.[yolo26]'`.
defaults: [yolo26_l, _self_]
name: yolo26_m
net:
  scale: m
published_weights: yolo26m_coco
