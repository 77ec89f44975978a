# `udav demo`: the whole comparison on two embedded synthetic flights (D1, D2), on 2 CPU cores.
# Copy this file to start a config for your own flights: replace `synthetic:` by `path: FLIGHT_DIR`.
name: demo
out_dir: runs/demo
flights:                          # two flights of different terrain, like the paper's D1 and D2
  - name: D1                      # a meadow trail: a few rocks on it, two people crossing
    synthetic: {seed: 5, options: {n_frames: 72, annotate_every: 2, lookahead_s: 14.0}}
    n_test_frames: 10             # 72 frames of 960x540, 22 annotated frames, 110 queries
  - name: D2                      # a narrower, winding, rocky trail with more traffic
    synthetic: {seed: 6, options: {n_frames: 72, annotate_every: 2, lookahead_s: 14.0, density: 1.4, trail_width_m: 1.8,
                                   trail_meander_m: 7.0, trail_wavelength_m: [18.0, 36.0],
                                   trail_obstacles_per_100m: 20.0, crossers: 3, lighting: 0.18}}
    n_test_frames: 10
tracks: {ugv: track}              # the localiser from the first frame's LabelMe box, as on a real flight
split: {block_size: 2, val_fraction: 0.15}   # blocks of 2 annotated frames (seed: seeds.split)
segmentation:
  enabled: true
  source: predicted               # cost maps from the trained model, as in the paper
  config:                         # baselines/segmentation/configs/segformer-small.yaml, 10 epochs
    name: segformer-small
    model: {family: segformer, variant: b0}
    augment: {scale_min: 0.8, scale_max: 1.25, max_angle_deg: 10, class_balanced: 0.6}
    train: {epochs: 10, batch_size: 8, crop_size: 128, crops_per_frame: 20, lr: 0.0015, val_from: 9,
            weight_decay: 0.01, warmup_fraction: 0.05, schedule: poly,
            class_weights: inverse_frequency, class_weight_max: 8}
    infer: {mode: slide, window: 544, stride: 416, batch_size: 1}
costs:                            # the paper's nine classes (lethal but background) with a clearance
  clearance: {inscribed_radius: 0.0, inflation_radius: 1.2, cost_scaling_factor: 3.0,
              inflation_cost: 20.0, units: m}   # margin: extra cost decaying over 1.2 m from obstacles
planners:
  human: true
  astar: true
  classical_udav:                 # taus from the validation queries' u_max: 0, 10, ..., 100 % reconsidered
    {enabled: true, k: 5, k_ref: 5, taus: auto, tau: auto}   # tau: the grid point nearest 50 % on validation
  vlm:
    backend: none                 # openai (vLLM) or transformers adds the Qwen rows, see README
m: 16
seeds: {split: 0, segmentation: 0, sampling: 0, bootstrap: 0}
