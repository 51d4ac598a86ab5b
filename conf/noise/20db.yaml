# Any SNR by override: noise.snr_db=10 (the Table I column stays the 20 dB one)
name: 20db
snr_db: 20.0
