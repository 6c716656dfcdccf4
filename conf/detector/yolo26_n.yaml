# YOLO26-N: ultralytics' yolo26.yaml at scale n (2.41M parameters fused with COCO's 80 classes), with YOLO26-L's
# recipe (yolo26_l.yaml). Needs the optional extra (ultralytics, AGPL-3.0): `pip install -e '.[yolo26]'`.
defaults: [yolo26_l, _self_]
name: yolo26_n
net:
  scale: n
published_weights: yolo26n_coco
