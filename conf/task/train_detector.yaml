# @package task
# Train the person detector (config group `detector`) on its training domain, then report the twelve COCO
# box statistics on `evaluate_splits` in each of `evaluate_domains` (null: the training domain).
name: train_detector
fn: synloc_exp.tasks.train_detector.run
out_dir: null            # null: the run's output folder; training resumes from <out_dir>/checkpoints/last.ckpt
evaluate_splits: [test]
evaluate_domains: null   # e.g. [full, sahi_crops]: a whole-frame detector on crops too
