"""The detector's training: ``DetectorModule`` (loss, EMA, box-AP validation), the window data module
(full frames or SAHI crops, cached), the task-aligned assigner and the detection loss, and YOLO26's loss
(ultralytics' own E2E loss, ``yolo26_loss``)."""
