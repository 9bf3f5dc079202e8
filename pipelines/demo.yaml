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

match:                     # every session against every other, with each model
  out: demo-output/matches
  db: [00-base, 01-reverse, 02-lane]
  queries: [00-base, 01-reverse, 02-lane]
  top_k: 25

report:                    # demo-output/report/report.md: the models side by side
  out: demo-output/report
  protocol: nclt           # true match within 15 m
