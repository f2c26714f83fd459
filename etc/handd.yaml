# /etc/handd/handd.yaml: the installed configuration of handd (`handd run` reads it; systemd starts it).
#
# Every key is optional: a missing key takes the default shown here. Unknown keys and out-of-range values
# stop the daemon at start with a message naming the key (`journalctl -u handd`), before anything moves.
# Units are in the names: _s seconds, _hz hertz, _db decibels, v_ volts, _c degrees Celsius.
# After an edit: `sudo systemctl restart handd`, then `handctl status`.

audio:
  # microphone (PyAudio, a USB microphone) or wav (a recording, for tests and demos); stalling is fault
  # injection for tests (the recording, stopping for stall_for_s after stall_after_s of audio)
  source: microphone
  # No audio for this many wall-clock seconds (a USB microphone unplugged, PyAudio reopening it) relaxes
  # the hand and puts it in `fault` (handctl status: fault_reason "audio stall") until audio returns. Then
  # the fault clears itself to `disarmed` (or `stopped` if `handctl stop` came meanwhile), never to armed:
  # the hand stays relaxed until the wearer says "on" (or `handctl arm`). The thermal guard, on-time limit
  # and slew run on the wall clock whatever the audio does. 0.2-30 s, and at least two chunks.
  stall_s: 2.0
  capture:
    # input device: default, a device index, or part of its name as `arecord -L` / PyAudio lists it
    # (for example "USB"); an exact name wins over a partial one
    device: default
    # rate to open the device at, Hz (0 = the device's default); 44.1/48 kHz is resampled to 16 kHz
    device_rate_hz: 0
    # channels to open (0 = mono if the device offers it, else stereo, mixed down)
    channels: 0
    # samples per chunk handed to the pipeline, at 16 kHz (1600 = 100 ms)
    chunk_samples: 1600
    # chunks the capture queue holds before the oldest is dropped (counted as overruns in `handctl status`)
    queue_chunks: 50
    # a device that fails or vanishes is reopened after retry_initial_s, doubling up to retry_max_s
    retry_initial_s: 0.5
    retry_max_s: 10.0
    # wall-clock seconds without audio after which the device is reopened
    stall_timeout_s: 2.0

model:
  # the keyword model; its .json sidecar (labels, feature parameters, window, sha256) must sit beside it.
  # whisper.tflite: the Whisper tiny.en encoder + head (1.5 s windows, about 30 ms of one core per
  # utterance); kws.tflite: the int8 DS-CNN (1 s, about 1 ms), the low-power option; paper.tflite: the
  # paper's Table I (docs/MODEL.md)
  path: /opt/handd/share/handd/models/whisper.tflite
  # TFLite interpreter threads (1 is enough)
  threads: 1
  # XNNPACK delegate: 3x faster for the kws int8 model here and used for the whisper model's float
  # matrix products, but slower for the paper model (set false for it); see bench/results/REPORT.md
  xnnpack: true
  # the speaker encoder owner-only matches voices with (GE2E, docs/ENROLL.md); empty: the keyword
  # model's own embedding (much weaker at telling voices apart)
  speaker_path: /opt/handd/share/handd/models/ge2e.tflite

trigger:
  # the speech test per 10 ms frame: energy (level over the adaptive noise floor), webrtc (WebRTC VAD) or
  # silero (Silero VAD, ONNX, on onnxruntime; about 2 % of a core); webrtc needs the vad extra
  # (pip install 'handd[vad]'). Silero, with the hangover and the threshold below, was chosen for the
  # whisper model on the validation streams: docs/MODEL.md, "The trigger in continuous noise"
  # (the built-in defaults, energy with 12 frames of hangover and threshold 0.7, were chosen for kws)
  vad: silero
  # webrtc only: aggressiveness 0-3 (3 rejects the most non-speech)
  webrtc_mode: 3
  # silero only: speech probability that starts speech (it ends 0.15 lower)
  silero_threshold: 0.5
  # speech starts this far above the adaptive noise floor, dB (raise it in a loud place; energy only)
  margin_db: 9.0
  # frames quieter than this are never speech, dBFS
  min_level_dbfs: -60.0
  # an utterance also ends once frames stay this far below its loudest frame, dB (keeps the latency low
  # when the noise after a word is uneven)
  release_below_peak_db: 20.0
  # after such a word, no new utterance starts until its sound is over, or for at most this long, s
  tail_max_s: 0.3
  # quiet 10 ms frames that end an utterance (each adds 10 ms of latency; silero already smooths its own
  # end, so 6 instead of energy's 12 keeps the p95 latency under 300 ms)
  hangover_frames: 6
  # shorter sounds are ignored, s
  min_speech_s: 0.06
  # a sound this long is classified at once; the rest of it is ignored, s
  max_speech_s: 1.5
  # the window also takes the audio that came in the same capture chunk after the utterance was declared
  # over, up to this long: no latency (the daemon classifies once the whole chunk is in), and more of the
  # word's end in the window (0.1: the whole rest of a 100 ms chunk; chosen on the validation streams,
  # both beds: docs/MODEL.md, "The rest of the chunk"), s
  chunk_rest_s: 0.1
  # a window the decision finds close to its threshold (decision.second_look_from) is classified once more,
  # ending this long after the speech end: only those words wait for it (docs/MODEL.md), s (0: never)
  second_look_s: 0.3

decision:
  # minimum confidence (top-1 probability) for a word to become a command, 0-1 (0.85 for the whisper model
  # with silero and the second look below; 0.75 without it: docs/MODEL.md)
  threshold: 0.85
  # a window rejected with its best command at or above this (below the threshold) gets the trigger's
  # second look (trigger.second_look_s), which then decides; null: never
  second_look_from: 0.5
  # per-word thresholds replacing `threshold`, for example {zero: 0.8} (quote on and off: {'off': 0.5});
  # a word the model does not know is an error
  word_thresholds: {}
  # seconds after an accepted word during which other words are rejected (`off` always gets through)
  refractory_s: 1.0
  # the wearer's enrollment (`handctl enroll` writes it here, in the unit's StateDirectory); a missing file
  # is no enrollment, a corrupt one or one made for another model is refused and the general model runs
  enrollment: /var/lib/handd/enrollment.json
  # accept commands only in the enrolled wearer's voice (`handctl owner-only on|off` switches it live);
  # without a usable voice profile (no enrollment, a refused one) every command is rejected: fail closed
  owner_only: false
  # with owner-only off and an enrollment with a voice profile: the confidence a word needs in a voice that
  # is not the wearer's (below the voice profile's threshold), or in any voice when the speaker encoder is
  # not loaded; the wearer's voice keeps `threshold`. The speaker encoder runs only for windows between
  # the two (about 45 ms of one core each here). What it does (measured at threshold 0.7, on the test
  # speakers enrolled with 5 takes a word): other words accepted as commands 2.3 % -> 0.9 % for the same
  # 99.3 % of the wearer's commands; what it costs: other speakers' commands accepted 93.5 % -> 59 %
  # (docs/ENROLL.md). null (or a value at or below `threshold`): every voice gets `threshold`
  other_voice_threshold: 0.99

enroll:
  # `handctl enroll`: the words prompted, takes per word (3-20), seconds of free speech for the voice
  words: [zero, one, two, three, four, five, "on", "off"]
  takes: 5
  free_speech_s: 6.0

gestures:
  # word -> [thumb, index, middle, ring, little]; 1 = full contraction, 0 = relaxed.
  # The digit is the number of extended fingers.
  poses:
    zero: [1, 1, 1, 1, 1]
    one: [1, 0, 1, 1, 1]
    two: [1, 0, 0, 1, 1]
    three: [1, 0, 0, 0, 1]
    four: [1, 0, 0, 0, 0]
    five: [0, 0, 0, 0, 0]
  # state at start-up: disarmed (say "on" first), armed, or stopped (nothing moves until `handctl arm`)
  start_state: disarmed
  # "off" relaxes every finger and disarms (false: "off" only relaxes)
  off_disarms: true

controller:
  # One entry per DAC channel in use. v_full_scale is the channel's hardware full scale (set by the board's
  # gain resistors, 3.3-15.8 V); v_max the software limit at full contraction. The thermal guard estimates
  # each actuator's temperature from the commanded power (first order: resistance_ohm,
  # thermal_resistance_k_per_w, time_constant_s) and cuts the drive back within cutback_margin_c of limit_c;
  # no channel is driven longer than max_on_s without a cooldown_s rest.
  # Defaults: a twisted-coiled nylon muscle, 24 ohm, 9 V (0.375 A, 3.4 W), nylon softens above ~120 C.
  channels:
    - {name: A, finger: thumb, v_full_scale: 12.0, v_max: 9.0, resistance_ohm: 24.0,
       thermal_resistance_k_per_w: 30.0, time_constant_s: 15.0, limit_c: 110.0, cutback_margin_c: 15.0,
       max_on_s: 120.0, cooldown_s: 30.0}
    - {name: B, finger: index, v_full_scale: 12.0, v_max: 9.0, resistance_ohm: 24.0,
       thermal_resistance_k_per_w: 30.0, time_constant_s: 15.0, limit_c: 110.0, cutback_margin_c: 15.0,
       max_on_s: 120.0, cooldown_s: 30.0}
    - {name: C, finger: middle, v_full_scale: 12.0, v_max: 9.0, resistance_ohm: 24.0,
       thermal_resistance_k_per_w: 30.0, time_constant_s: 15.0, limit_c: 110.0, cutback_margin_c: 15.0,
       max_on_s: 120.0, cooldown_s: 30.0}
    - {name: D, finger: ring, v_full_scale: 12.0, v_max: 9.0, resistance_ohm: 24.0,
       thermal_resistance_k_per_w: 30.0, time_constant_s: 15.0, limit_c: 110.0, cutback_margin_c: 15.0,
       max_on_s: 120.0, cooldown_s: 30.0}
    - {name: E, finger: little, v_full_scale: 12.0, v_max: 9.0, resistance_ohm: 24.0,
       thermal_resistance_k_per_w: 30.0, time_constant_s: 15.0, limit_c: 110.0, cutback_margin_c: 15.0,
       max_on_s: 120.0, cooldown_s: 30.0}
  # fastest rise of a channel's drive, V/s (relaxing is never slowed)
  slew_v_per_s: 20.0
  # temperature the thermal estimate starts from, C
  ambient_c: 25.0

hardware:
  # ltc2605: the DAC board through smbus2 on /dev/i2c-<actuator.i2c_bus>; simulated: the in-package fake
  driver: ltc2605
  # One daemon per DAC board: an exclusive lock on <lock_dir>/i2c-<bus>-0x<address>.lock is taken before
  # the first DAC write (a second daemon exits with one line on stderr and writes nothing). Empty: /run/handd
  # (systemd's RuntimeDirectory) for ltc2605, the control socket's folder for simulated.
  lock_dir: ""

actuator:
  # the I2C bus of the DAC board (N of /dev/i2c-N) and its 7-bit address (0x41: CA0-CA2 floating; one of
  # the 27 the datasheet's Table 2 lists, 0x10-0x13 .. 0x70-0x72; never 0x73, the global address).
  # The 40-pin header's pins differ per module (`i2cdetect -l` lists the buses; docs/INSTALL.md):
  #   module                 pins 3 (SDA) / 5 (SCL)   pins 27 (SDA) / 28 (SCL)
  #   Orin (JetPack 6, 5)    /dev/i2c-7               /dev/i2c-1
  #   Xavier (JetPack 5)     /dev/i2c-8               /dev/i2c-1
  #   Nano (JetPack 4 only)  /dev/i2c-1               /dev/i2c-0
  # `sudo make install` allows this bus in the unit (a drop-in); after changing it, run it again.
  i2c_bus: 1
  address: 0x41
  # shortest time between two DAC updates, s
  min_interval_s: 0.02
  # I2C errors are retried with a doubling backoff; after fault_after_failures in a row the hand goes to
  # `fault` (relaxed; `handctl status` shows it) until the bus answers again and `handctl` clears it
  retry_backoff_s: 0.05
  retry_backoff_max_s: 1.0
  fault_after_failures: 5
  # time allowed to relax every channel at shutdown, s
  relax_deadline_s: 1.0
  # while a finger is held and nothing changes, a no-op is written this often so that a bus that dies under
  # a held pose is found (and the hand faulted) within seconds, not at the next change; 0: never, s
  keepalive_s: 1.0

control:
  # the handctl socket (systemd's RuntimeDirectory=handd makes /run/handd)
  socket_path: /run/handd/control.sock
  # who may connect: root, the handd user and members of group handd always (SO_PEERCRED and the peer's
  # supplementary groups are checked); list other user or group ids here
  allowed_uids: []
  allowed_gids: []
  socket_mode: 0660
  # connections served at once (watchers included). `handctl stop`, `status` and `ping` are answered even
  # beyond it: the emergency stop can never be locked out by watchers or idle connections
  max_clients: 8
  # connections that have not sent a request yet; one more closes the oldest of them
  max_waiting: 8

log:
  # auto: JSON lines unless stdout is a terminal (journald keeps them); json; console
  format: auto
  # Flood limit on routine per-request records (the control socket's control_request, control, refused,
  # and override/release gestures): routine_burst per user and op and routine_total of all kinds are written
  # per routine_interval_s window; the rest are counted in one records_suppressed summary per window.
  # Safety records (fault, ontime_limit, thermal_cutback, stop, i2c_*, ...) are never limited, and journald
  # (10,000 messages per 30 s per service by default, then it drops everything) is never pushed to its limit.
  routine_interval_s: 10.0
  routine_burst: 20
  routine_total: 100
