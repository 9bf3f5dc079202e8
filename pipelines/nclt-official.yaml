# NCLT logs with the authors' released weights and the released projection (bit-exact).
# Convert NCLT sessions first (`cvtstream convert nclt ...`), put the released checkpoint
# (pretrained_model.pth.tar) where `weights` says, then:
#
#   cvtstream run pipelines/nclt-official.yaml
index:
  sources: [data/nclt/*.mcap]
  out: output/nclt-index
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
