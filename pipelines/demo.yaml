# The demo job (`make demo`): simulate a small fleet, train CVTNet briefly on its first
# session, index every session with it and with the Scan Context baseline, match every session
# against every other, verify each top-1 by registering the two scans, and write the report. Relative paths are relative to where you run.
#
#   cvtstream run pipelines/demo.yaml
synth:
  out: demo-output/fleet
  sessions: 3            # 00-base, 01-reverse (driven back the other way), 02-lane
  scans_per_session: 120
  sensor: vlp16
  seed: 7

train:                     # brief: 2 epochs of 40 tuples, about 3.5 minutes on 2 cores
  out: demo-output/model/cvtnet.pth.tar
  sessions: [demo-output/fleet/00-base.mcap]
  val: [demo-output/fleet/02-lane.mcap]
  preset: vlp16
  epochs: 2
  anchors_every: 3
  lr: 5.0e-5               # from a random start; the paper's 5e-6 barely moves it in 2 epochs
  for_models: [cvtnet]     # the index's cvtnet model uses the trained checkpoint

index:
  sources: [demo-output/fleet]
  out: demo-output/index   # one index per model: demo-output/index/<model>/
  engine:
    kind: local
    workers: 1
  models:
    cvtnet:
      descriptor: cvtnet
      weights: null         # replaced by the train stage's checkpoint, with its preset (vlp16)
      precision: auto
    scancontext:
      descriptor: scancontext

match:                     # every session against every other, with each model
  out: demo-output/matches
  db: ["*"]                # names or globs; a session is never its own database
  queries: ["*"]
  top_k: 25
  verify: {}               # register each top-1 (small_gicp): verified loop closures, poses

report:                    # demo-output/report/report.md: the models side by side
  out: demo-output/report
  protocol: nclt           # true match within 15 m
