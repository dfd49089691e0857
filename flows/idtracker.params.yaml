# Overlay for ../shared/data/idtracker_test_A.avi (eight zebrafish, 1160x938, dark fish on white).
# fishflow run --params flows/idtracker.params.yaml
source:
  path: ../../shared/data/idtracker_test_A.avi   # relative to this file
segment:
  roi: [0, 0, 955, 938]   # a transparent box stands at x > ~955: its walls make false blobs
  min_area: 100           # single fish ~500 px
track:
  gate_px: 20.0
