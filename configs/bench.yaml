# epneu-rt on the real bench: SocketCAN can0, wall-clock 1 kHz timer loop, real-time scheduling.
# Every key not written here takes its default (epneu_rt/config/schema.py; `epneu-run --print-config`).
#
# BEFORE THE FIRST RUN ON HARDWARE -- check, in this order:
#  1. Rehearse on vcan0 first: `scripts/hil-vcan` runs this file's settings against the bench
#     emulator (same frames, simulated plant). Do not go to hardware if that fails.
#  2. The CAN interface: `ip link set can0 down; ip link set can0 type can bitrate 1000000 restart-ms 100;
#     ip link set can0 txqueuelen 100; ip link set can0 up`. The bitrate must be the nodes' (can.bitrate
#     below is only documentation for SocketCAN; the kernel's setting rules). With the default txqueuelen
#     of 10 a short stall of the bus fills the queue (ENOBUFS; counted, fault after
#     can.max_tx_failures writes in a row).
#  3. `ip -details -statistics link show can0`: state ERROR-ACTIVE and no bus errors. The daemon
#     treats every CAN error frame as a fault (bus-off included), so a noisy bus stops it at once.
#  4. The frame layout (hal/epneu.dbc, IDs below) against the sensor node's and servo-distributors'
#     firmware: with the nodes on and the daemon off, `candump -L can0 | python -m cantools decode
#     hal/epneu.dbc` must show plausible values: position in m with 0 at mid-stroke (0.1 um per bit),
#     p_P / p_N ABSOLUTE pressures in Pa (20 Pa per bit; about 1.0e5 at rest without supply -- a gauge
#     sensor would read 0 and the controller would be wrong), the sensor counter +1 per frame, one frame
#     per millisecond (= loop.rate_hz; `candump -t d can0` shows the spacing).
#  5. Polarity, supply off: command a small u by hand (`cansend can0 101#F401000000` = +0.5 V to P and
#     `cansend can0 102#0CFE000000` = -0.5 V to N) and check that the piston moves towards +position
#     with the supply on at low pressure. If it moves the other way, fix the wiring or the sensor's
#     sign, not the controller.
#  6. Safe value: safety.safe_voltage (0 V) must be the servo-distributors' closed centre position, and
#     each servo-distributor must go there by itself when command frames stop (its own timeout) --
#     the daemon cannot command anything once the bus or the PC is gone.
#  7. The stroke: safety.stroke_limit and plant.stroke (0.072 m) against the real mechanical stroke,
#     with the reference's amplitude + offset well inside stroke_limit - stroke_margin.
#  8. Real time: run as root or with CAP_SYS_NICE/CAP_IPC_LOCK (SCHED_FIFO 80, mlockall); the summary's
#     timing.realtime says what was granted. Check wake-up latency with a dry run first.
#  9. The first run with reduced supply pressure and a short duration; watch the fault list.
hal:
  backend: socketcan
loop:
  rate_hz: 1000
  mode: realtime
  trigger: timer            # the PC's clock paces the loop; sensor_frame = one cycle per sensor frame
  duration: 10.0            # s; 0 = until SIGINT/SIGTERM
  overrun_policy: fault     # on hardware a late cycle is a fault, not a statistic
  overrun_fault_streak: 5
  priority: 80
  lock_memory: true
can:
  interface: socketcan
  channel: can0
  dbc: epneu.dbc            # next to this file, else the copy shipped in the package (hal/epneu.dbc)
  bitrate: 1000000
  ids: {command_p: 0x101, command_n: 0x102, sensors: 0x201, status: 0x301,
        load_command: 0x103, load_sensor: 0x202}   # the load's two: used only with load.enabled
  stale_after_s: 0.005      # newest sensor frame older than 5 periods: fault "stale"
  max_tx_failures: 5        # writes in a row that lost a frame (ENOBUFS) before fault "tx_queue_full"
  max_bad_frames_per_s: 10.0  # wrong-length frames + counter jumps per second before fault "bad_frames"
  receive_own_messages: false
# The perturbation actuator (issue 27): off until its controller node's frames are known (check
# them as in 4. above against EPNEU_LOAD_CMD / EPNEU_LOAD_SENSOR). With `enabled: true` the daemon
# sends the disturbance section as its force reference from each experiment's t = 0, refuses to arm
# beyond max_force / max_rate, and sends it 0 N in every safe state, before the valves' safe value.
load:
  enabled: false
  max_force: 1500.0         # N: the load cylinder's rating (80 mm bore at 3 bar differential ~ 1.5 kN)
  max_rate: 20000.0         # N/s
sensors:
  ideal: false              # the bench measures position and pressures only (Levant differentiator)
safety:
  enabled: true
  safe_voltage: 0.0         # see 6. above
  on_fault: exit            # first runs: stop at the first fault (outputs safe, exit code 3)
record:
  path: runs/bench.mcap
