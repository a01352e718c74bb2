# A small synthetic dataset: 4 bodies x 2 clips (walk, wave), every output and the three renders.
# 4 bodies x 2 windows x 24 frames = 192 samples in 4 shards of 48.
#   bodies dataset plan examples/datasets/small.yaml
#   bodies dataset run examples/datasets/small.yaml --out /tmp/small
name: small
seed: 7
shard_size: 48
bodies:
  count: 4
  rig: game_engine
  sex: {female: 0.5, male: 0.5}
  age: [20, 70]
  measurements:            # drawn uniformly per body (cm, kg); leave out for population draws
    height: [155, 195]
    weight: [50, 100]
motions:
  clips:
    - {name: walk, weight: 1}
    - {name: wave, weight: 1}
  sequences_per_body: 2
  window: 24               # frames per sequence
  fps: 30
  stride: 6                # window starts every 6 frames
cameras:
  count: 2
  distance: [3.0, 4.0]     # metres from the hips
  elevation: [0, 20]       # degrees above the horizon
  azimuth: [-180, 180]     # degrees, 0 = in front of the body
  focal_mm: 35             # full-frame equivalent
  resolution: [320, 240]
outputs: [joints3d, keypoints2d, vertices, measurements, parts, depth, segmentation, rgb]
vertices_dtype: float16
