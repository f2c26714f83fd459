# The same daemon on any machine: a looped recording instead of the microphone, the simulated LTC2605
# instead of the I2C board. `handd run --config etc/demo.yaml`, then `handctl status` in another terminal.
audio:
  source: wav
  wav_path: ../demo/demo.wav
  loop: true
  realtime: true
model:
  path: ../models/whisper.tflite
hardware:
  driver: simulated
control:
  socket_path: /run/handd/control.sock
