# The paper's grid as one Hydra multirun of experiments.run (python -m experiments.reproduce):
# 3 systems x {clean, 20 dB} x {BLRAN, tcBLRAN}, each run resumed or reused, then the summary.
# Any run override applies to every cell; a sweep override on the command line replaces the
# grid's own (system=pendulum, model=blran,tcblran,tcblran_plus). The summary, figures and runs/
# go to OUT with hydra.sweep.dir=OUT/runs.
defaults:
  - config
  - _self_

run:
  resume: true

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      system: pendulum,duffing,vdp
      noise: clean,20db
      model: blran,tcblran
  sweep:
    dir: results/runs
    subdir: ${system.name}_${noise_label:${noise.snr_db}}_${model.name}
  callbacks:
    report:
      _target_: tcblran_studies.report.WriteReport
