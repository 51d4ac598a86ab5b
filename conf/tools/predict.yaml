# python -m experiments.predict run_dir=DIR input=IN.npz output=OUT.npz [overwrite=true]
# Writes nothing but OUT.npz: no Hydra output folder, logs to the terminal. OUT.npz lies in no run
# folder; an existing one is replaced only with overwrite=true.
defaults:
  - predict_schema
  - tool
  - override hydra/job_logging: stdout
  - _self_
