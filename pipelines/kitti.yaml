# KITTI odometry sequences (converted with `cvtstream convert kitti ...`): CVTNet with the
# released (NCLT-trained) weights on the released projection, beside Scan Context. The
# released weights were never trained on KITTI; train your own (`cvtstream train`) for best
# results and point `weights` at it, without `preset`: the checkpoint records its own.
#
#   cvtstream run pipelines/kitti.yaml
index:
  sources: [data/kitti/*.mcap]
  out: output/kitti-index
  engine:
    kind: local
  models:
    cvtnet:
      descriptor: cvtnet
      weights: weights/pretrained_model.pth.tar
      preset: official-nclt
      precision: auto
    scancontext:
      descriptor: scancontext
