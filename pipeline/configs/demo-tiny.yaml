# A shrunken demo for CI: the 24-frame test flight (every frame labelled, so the narrow
# SegFormer has 22 training frames) and a 4-epoch model that learns enough for every
# planner to plan: its test-frame cost maps leave the background traversable.
name: demo-tiny
out_dir: runs/demo-tiny
flights:
  - name: S1
    synthetic: {seed: 7, tiny: true, options: {label_all_frames: true}}
    n_test_frames: 2
split: {block_size: 1, val_fraction: 0.0}
segmentation:
  enabled: true
  source: predicted
  config:
    name: segformer-tiny
    model: {family: segformer, variant: b0, hidden_sizes: [16, 32, 80, 128], decoder_hidden_size: 64}
    train: {epochs: 4, batch_size: 8, crop_size: 96, crops_per_frame: 4, lr: 0.004, progress: false}
    infer: {mode: slide, window: 160, batch_size: 2}
planners:
  # listed taus: this split has no validation frames, which taus: auto (the demo's) derives them from
  classical_udav: {enabled: true, k: 4, k_ref: 3, taus: [0.02, 0.05, 0.1], tau: 0.05}
closed_loop: {workers: 1, max_queries: 5}   # serial (the kill test kills the driver mid-stage); 5 of 10 queries
m: 16
