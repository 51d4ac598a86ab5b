# python -m experiments.predict run_dir=DIR input=IN.npz output=OUT.npz
# Writes nothing but OUT.npz: no Hydra output folder, logs to the terminal.
defaults:
  - predict_schema
  - tool
  - override hydra/job_logging: stdout
  - _self_
