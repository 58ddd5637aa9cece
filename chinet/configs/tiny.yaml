# For tests: a few seconds of CPU per stage.
input: {width: 64, height: 42}
net: {width: 0.125, hidden: 32, lstm_layers: 2, dropout: 0.2, zoneout_h: 0.15, zoneout_c: 0.15}
stage1: {epochs: 2, samples: 64, az_step: 45, el_step: 45, depth_bins: 2, batch: 16, lr: 0.003, cycles: 5}
stage2: {epochs_cnn: 2, epochs_rnn: 2, batch: 8, lr: 0.003, cycles: 5, window: 8, stride: 4, chunk_lengths: [8, 16]}
stage3: {epochs: 2, lr: 0.001, step_every: 9, gamma: 0.5, patience: 3, train_cnn: false}
augment: {zoom: 0.1, brightness: 0.1, contrast: 0.1, blur_p: 0.2, noise: 0.01, dropout_p: 0.005, rot_deg: 1.0}
val_fraction: 0.15
seed: 0
