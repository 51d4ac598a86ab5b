name: clean
snr_db: null
