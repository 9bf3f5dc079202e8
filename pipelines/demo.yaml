# The demo job (`make demo`): simulate a small fleet, then index it with CVTNet and with the
# Scan Context baseline, side by side. Relative paths are relative to where you run from.
#
#   cvtstream run pipelines/demo.yaml
synth:
  out: demo-output/fleet
  sessions: 3            # 00-base, 01-reverse (driven back the other way), 02-lane
  scans_per_session: 40
  sensor: vlp16
  seed: 7

index:
  sources: [demo-output/fleet]
  out: demo-output/index   # one index per model: demo-output/index/<model>/
  engine:
    kind: local
    workers: 1
  models:
    cvtnet:
      descriptor: cvtnet
      preset: vlp16         # the demo sensor's projection
      weights: null         # no weights: a random model, labelled as such in the metadata
      precision: auto
    scancontext:
      descriptor: scancontext
