// The realtime CiA 402 plant's compiled serving loop (included by _arm_native.cpp after
// _mit_server.hpp, whose clock, integration and send it uses; Python side:
// virtual_bus/cia402_server.py).
//
// Why: at 1-1.5 kHz the plant emulator wakes for every RPDO (three per cycle) and every SYNC.
// Each wake that runs Python first reloads the interpreter's working set, which the hub and the
// controller, on the same two CPUs, evicted meanwhile: at 95 % of the CiA 402 wire the Python way
// took ~45 % of a CPU, and the hub, at the same priority, waited 15-25 % of the time for one.
// Here it takes ~17 %, and the hub waits 5-7 % (docs/performance.md, "Sixteenth session").
// Here a wake reads the hub's datagram and, for the steady state of drives in OPERATION ENABLED
// (CST), does what Cia402DeviceGroup and Emulator._answer_then_integrate do, in the same order
// and arithmetic: an RPDO latched; a SYNC answered (each drive's due TPDOs packed from its
// values, sent in id order with their ready time), the held torques snapshot, the latched RPDOs
// applied, then the arm integrated to the SYNC on the held torques and a period on the new ones.
// Anything else (another frame, a control message, a controlword that leaves OPERATION ENABLED,
// a SYNC that finds the arm stalled, a fault or disturbance step in the cycle, the drives'
// timers) returns to Python with the datagram left in the receive buffer.
//
//   cia_server(model, consts, state, keeps, fd, rx, substep_s, period_s, lag_max_s, trace, answer_delay_s)
//       -> capsule
//       consts: n × CIA_NC float64 (cia::Const, _cia402_layout.hpp); state: n × CIA_NF float64 (cia::State);
//       keeps: 65536 bytes, nonzero where a controlword keeps a drive in OPERATION ENABLED;
//       trace: None, or float64 k × 4 rows (wall time, data bytes as the third value's bits, CAN id +
//       4096 × length, the frame's timestamp) for tests to replay the frames the Python way.
//   cia_serve(server, io) -> reason (SERVE_TIMER, SERVE_DATAGRAM, SERVE_NONFINITE)
// io (float64, CIA_IO_SIZE + 2n): the scalars of cia::Io, then the arm's q and dq; read on entry, the
// arm, seq and cycle fields written back, the counters added to. The state array is read and
// written in place.
#pragma once

#include <array>
#include <cstdint>
#include <vector>

#include "_cia402_layout.hpp"
#include "_plant_server.hpp"

namespace {

constexpr const char* kCiaCapsule = "virtual_bus._arm_native.cia_server";

struct CiaServer {
  Plant* plant = nullptr;
  std::array<PyObject*, 6> held_objects{};  // strong references: the arrays stay alive and in place
  Py_buffer consts_view{}, state_view{}, keeps_view{}, rx_view{}, trace_view{};
  const double* consts = nullptr;
  double* state = nullptr;
  const std::uint8_t* keeps = nullptr;
  std::uint8_t* rx = nullptr;
  double* trace = nullptr;
  long trace_rows = 0;
  long n = 0;
  int fd = -1;
  double substep = 0.0, period = 0.0, lag_max = 0.0, answer_delay = 0.0;
  bool stamps = false;  // TPDOs carry their ready time: the SYNC's stamp + answer_delay
  std::vector<int> route = std::vector<int>(2048, -1);  // RPDO COB-ID -> drive · SLOTS + slot
  std::vector<std::uint8_t> pending;                     // a SYNC's TPDOs, cia::kStamped bytes each
  std::vector<long> order;
  Vector q, v, held, tau;
  double t = 0.0;
  double latch_seq = 0.0;

  ~CiaServer() {
    for (Py_buffer* view : {&consts_view, &state_view, &keeps_view, &rx_view, &trace_view})
      if (view->obj != nullptr) PyBuffer_Release(view);
    for (PyObject* obj : held_objects) Py_XDECREF(obj);
  }

  const double* c(long i) const { return consts + i * cia::NC; }
  double* s(long i) const { return state + i * cia::NF; }
  const double* rpdo(long i, long k) const { return c(i) + cia::RPDO0 + k * cia::SLOT; }
  const double* tpdo(long i, long k) const { return c(i) + cia::TPDO0 + k * cia::SLOT; }

  void note(double* io, double now, std::uint32_t id, long length, double stamp) {
    const long row = static_cast<long>(io[cia::IO_TRACED]);
    if (trace == nullptr || row >= trace_rows) return;
    double* r = trace + 4 * row;
    r[0] = now;
    std::memcpy(&r[1], rx + 8, 8);
    r[2] = static_cast<double>(id + 4096u * static_cast<std::uint32_t>(length));
    r[3] = stamp;
    io[cia::IO_TRACED] = static_cast<double>(row + 1);
  }

  // Cia402DeviceGroup.torques: permille_to_torque(applied) per drive
  void torques(Vector& out) const {
    for (long i = 0; i < n; ++i) out[i] = s(i)[cia::APPLIED] / 1000.0 * c(i)[cia::RATED_NM] * c(i)[cia::GEAR];
  }

  // the latched slots of drive i in the order they were first latched (rpdo_latch's dict order)
  long latched(long i, long* slots) const {
    long m = 0;
    for (long k = 0; k < cia::SLOTS; ++k)
      if (s(i)[cia::LATCH_ORDER0 + k] >= 0.0) slots[m++] = k;
    for (long a = 1; a < m; ++a)
      for (long b = a; b > 0 && s(i)[cia::LATCH_ORDER0 + slots[b]] < s(i)[cia::LATCH_ORDER0 + slots[b - 1]]; --b)
        std::swap(slots[b], slots[b - 1]);
    return m;
  }

  void count_seq(double* io, long size) {
    std::uint32_t seq;
    std::memcpy(&seq, rx + size - kTrailer + 12, 4);
    const std::uint32_t last = static_cast<std::uint32_t>(io[cia::IO_SEQ]);
    io[cia::IO_DROPS] += static_cast<double>(static_cast<std::uint32_t>(seq - last - 1u));
    io[cia::IO_SEQ] = static_cast<double>(seq);
    io[cia::IO_FRAMES] += 1.0;
  }

  // EmulatedDrive.on_rpdo for a synchronous RPDO to an OPERATIONAL drive: latched until the SYNC
  Taken on_rpdo(long size, long r, long length, double now, double* io) {
    const long i = r / cia::SLOTS, k = r % cia::SLOTS;
    const double* pdo = rpdo(i, k);
    if (length < static_cast<long>(pdo[cia::P_NBYTES]) || pdo[cia::P_TRANS] > 240.0) return LEFT;
    std::uint32_t can_id;
    std::memcpy(&can_id, rx, 4);
    double stamp;
    std::memcpy(&stamp, rx + size - kTrailer, 8);
    note(io, now, can_id, length, stamp);
    count_seq(io, size);
    double* row = s(i);
    row[cia::RPDO_TIME0 + k] = now;
    if (row[cia::LATCH_ORDER0 + k] < 0.0) row[cia::LATCH_ORDER0 + k] = latch_seq++;
    row[cia::LATCH_LEN0 + k] = static_cast<double>(length);
    std::memcpy(&row[cia::LATCH_DATA0 + k], rx + 8, 8);
    io[cia::IO_LAST_RX] = now;
    return TAKEN;
  }

  // Emulator._answer_then_integrate for one SYNC bus, or LEFT (nothing changed) where the Python
  // way does more than the steady state: see the file's head.
  Taken on_sync(long size, long length, double now, double* io) {
    const double at = now - io[cia::IO_T0];
    if (at - t > lag_max) return LEFT;  // the arm catches up first: Python
    const double t1 = at > t ? t + (at - t) : t;
    if (t1 + period >= io[cia::IO_STOP_AT_T]) return LEFT;  // a fault or step in this cycle
    long slots[cia::SLOTS];
    for (long i = 0; i < n; ++i) {  // each drive's controlword once its latched RPDOs applied
      double row[cia::NF];
      std::memcpy(row, s(i), sizeof(row));
      const long m = latched(i, slots);
      for (long j = 0; j < m; ++j)
        cia::apply_rpdo(row, rpdo(i, slots[j]), reinterpret_cast<const std::uint8_t*>(&row[cia::LATCH_DATA0 + slots[j]]));
      const long cw = static_cast<long>(row[cia::CONTROLWORD]);
      if (cw < 0 || cw > 0xFFFF || keeps[cw] == 0) return LEFT;
    }
    double stamp;
    std::memcpy(&stamp, rx + size - kTrailer, 8);
    std::uint32_t can_id;
    std::memcpy(&can_id, rx, 4);
    note(io, now, can_id, length, stamp);
    count_seq(io, size);
    io[cia::IO_LAST_RX] = now;
    io[cia::IO_CYCLE_START] = now;
    const int counter = length == 1 ? rx[8] : -1;
    // every drive samples its due TPDOs; they go out in id order (CAN arbitration), stably
    long m = 0;
    for (long i = 0; i < n; ++i) {
      double* row = s(i);
      const double count = (row[cia::SYNC_COUNT] += 1.0);
      for (long k = 0; k < cia::SLOTS; ++k) {
        const double* pdo = tpdo(i, k);
        const double trans = pdo[cia::P_TRANS];
        if (pdo[cia::P_ENABLED] == 0.0 || trans > 240.0) continue;
        bool due;
        if (trans != 0.0 && pdo[cia::P_SYNC_START] != 0.0 && c(i)[cia::SYNC_OVERFLOW] > 1.0 && counter >= 0) {
          double& started = row[cia::STARTED0 + k];
          if (started < 0.0) {
            if (counter != static_cast<int>(pdo[cia::P_SYNC_START])) continue;
            started = count;
          }
          due = std::fmod(count - started, trans) == 0.0;
        } else {
          due = trans == 0.0 || std::fmod(count, trans) == 0.0;
        }
        if (!due) continue;
        std::uint8_t* frame = pending.data() + m * cia::kStamped;
        std::memset(frame, 0, cia::kStamped);
        const std::uint32_t id = static_cast<std::uint32_t>(pdo[cia::P_COB]);
        std::memcpy(frame, &id, 4);
        frame[4] = static_cast<std::uint8_t>(cia::pack_tpdo(c(i), row, pdo, frame + 8));
        order[m] = m;
        ++m;
      }
    }
    auto id_of = [this](long j) {
      std::uint32_t id;
      std::memcpy(&id, pending.data() + j * cia::kStamped, 4);
      return id;
    };
    for (long a = 1; a < m; ++a)
      for (long b = a; b > 0 && id_of(order[b]) < id_of(order[b - 1]); --b) std::swap(order[b], order[b - 1]);
    const double ready = stamp + answer_delay;
    for (long j = 0; j < m; ++j) {
      std::uint8_t* frame = pending.data() + order[j] * cia::kStamped;
      if (stamps) std::memcpy(frame + cia::kFrame, &ready, 8);
      io[send_datagram(fd, frame, stamps ? cia::kStamped : cia::kFrame) ? cia::IO_FRAMES_TX : cia::IO_TX_ERRORS] += 1.0;
    }
    torques(held);  // the torques that held until this SYNC
    for (long i = 0; i < n; ++i) {  // EmulatedDrive.apply_latched, then _apply_controlword
      double* row = s(i);
      const long k_latched = latched(i, slots);
      for (long j = 0; j < k_latched; ++j) {
        const long k = slots[j];
        cia::apply_rpdo(row, rpdo(i, k), reinterpret_cast<const std::uint8_t*>(&row[cia::LATCH_DATA0 + k]));
        row[cia::LATCH_ORDER0 + k] = -1.0;
        row[cia::LATCH_LEN0 + k] = -1.0;
      }
      row[cia::PREVIOUS_CONTROLWORD] = row[cia::CONTROLWORD];
      const double limit = c(i)[cia::MAX_TORQUE];
      row[cia::APPLIED] = std::max(-limit, std::min(limit, row[cia::TARGET]));
    }
    // Emulator._integrate_cycle: to the SYNC on the held torques, then a period on the new ones
    if (at > t) {
      if (!hold_rk4(*plant, q, v, held, t, at - t, substep)) return TAKEN_NONFINITE;
      t += at - t;
    }
    io[cia::IO_TRIGGERS] += 1.0;
    torques(tau);
    if (!hold_rk4(*plant, q, v, tau, t, period, substep)) return TAKEN_NONFINITE;
    t += period;
    for (long i = 0; i < n; ++i) {  // Cia402DeviceGroup.set_state
      s(i)[cia::POSITION] = cia::counts(q[i], c(i)[cia::COUNTS_PER_RAD]);
      s(i)[cia::VELOCITY] = cia::counts(v[i], c(i)[cia::COUNTS_PER_RAD]);
    }
    return TAKEN;
  }

  Taken command(long size, double now, double* io) {
    if (size != kRxCan) return LEFT;
    std::uint32_t can_id, rx_flags;
    std::memcpy(&can_id, rx, 4);
    std::memcpy(&rx_flags, rx + size - kTrailer + 8, 4);
    if ((rx_flags & kEcho) || (can_id & (kEffFlag | kRtrFlag | kErrFlag))) return LEFT;
    const long length = rx[4];
    if (length > 8) return LEFT;
    if (can_id == cia::kSync) return length <= 1 ? on_sync(size, length, now, io) : LEFT;
    const int r = route[can_id & 0x7FF];
    return r < 0 ? LEFT : on_rpdo(size, r, length, now, io);
  }
};

CiaServer* cia_server_of(PyObject* capsule) {
  return static_cast<CiaServer*>(PyCapsule_GetPointer(capsule, kCiaCapsule));
}

void destroy_cia_server(PyObject* capsule) {
  delete static_cast<CiaServer*>(PyCapsule_GetPointer(capsule, kCiaCapsule));
}

PyObject* py_cia_server(PyObject*, PyObject* const* args, Py_ssize_t nargs) {
  if (nargs != 11) {
    PyErr_SetString(PyExc_TypeError, "cia_server(model, consts, state, keeps, fd, rx, substep_s, period_s, "
                                     "lag_max_s, trace, answer_delay_s)");
    return nullptr;
  }
  Plant* plant = plant_of(args[0]);
  if (plant == nullptr) return nullptr;
  auto server = std::make_unique<CiaServer>();
  CiaServer& sv = *server;
  sv.plant = plant;
  sv.n = plant->n;
  const long n = sv.n;
  if (!hold_view(args[1], sv.consts_view, "consts", n * cia::NC * 8, true) ||
      !hold_view(args[2], sv.state_view, "state", n * cia::NF * 8, true) ||
      !hold_view(args[3], sv.keeps_view, "keeps", 65536, false) ||
      !hold_view(args[5], sv.rx_view, "rx", 256, false))
    return nullptr;
  int slot = 0;
  for (int k : {0, 1, 2, 3, 5}) {
    Py_INCREF(args[k]);
    sv.held_objects[slot++] = args[k];
  }
  sv.consts = static_cast<const double*>(sv.consts_view.buf);
  sv.state = static_cast<double*>(sv.state_view.buf);
  sv.keeps = static_cast<const std::uint8_t*>(sv.keeps_view.buf);
  sv.rx = static_cast<std::uint8_t*>(sv.rx_view.buf);
  sv.fd = static_cast<int>(PyLong_AsLong(args[4]));
  if (sv.fd == -1 && PyErr_Occurred()) return nullptr;
  if (!finite_number(args[6], "substep_s", sv.substep) || !finite_number(args[7], "period_s", sv.period) ||
      !finite_number(args[8], "lag_max_s", sv.lag_max))
    return nullptr;
  if (!answer_delay_arg(args[10], sv.answer_delay, sv.stamps)) return nullptr;
  if (!(sv.substep > 0.0) || !(sv.period > 0.0) || sv.fd < 0) {
    PyErr_Format(PyExc_ValueError, "need substep_s > 0, period_s > 0 and a socket, got %g, %g, fd %d", sv.substep,
                 sv.period, sv.fd);
    return nullptr;
  }
  for (long i = 0; i < n; ++i) {
    for (long k = 0; k < cia::SLOTS; ++k) {
      const double* pdo = sv.rpdo(i, k);
      if (pdo[cia::P_ENABLED] == 0.0) continue;
      const double cob = pdo[cia::P_COB];
      if (!(cob >= 1.0 && cob <= 0x7FF) || cob == cia::kSync || sv.route[static_cast<int>(cob)] >= 0) {
        PyErr_Format(PyExc_ValueError, "drive %ld RPDO%ld: COB-ID %g is not a free RPDO id", i, k + 1, cob);
        return nullptr;
      }
      sv.route[static_cast<int>(cob)] = static_cast<int>(i * cia::SLOTS + k);
    }
  }
  if (!trace_arg(args[9], sv.trace_view, sv.trace, sv.trace_rows)) return nullptr;
  if (sv.trace != nullptr) {
    Py_INCREF(args[9]);
    sv.held_objects[slot] = args[9];
  }
  sv.pending.resize(static_cast<size_t>(n * cia::SLOTS * cia::kStamped));
  sv.order.resize(static_cast<size_t>(n * cia::SLOTS));
  for (Vector* vec : {&sv.q, &sv.v, &sv.held, &sv.tau}) vec->setZero(n);
  PyObject* capsule = PyCapsule_New(server.get(), kCiaCapsule, destroy_cia_server);
  if (capsule != nullptr) server.release();
  return capsule;
}

PyObject* py_cia_serve(PyObject*, PyObject* const* args, Py_ssize_t nargs) {
  if (nargs != 2) {
    PyErr_SetString(PyExc_TypeError, "cia_serve(server, io)");
    return nullptr;
  }
  CiaServer* sv = cia_server_of(args[0]);
  if (sv == nullptr) return nullptr;
  const long n = sv->n;
  Buffer io_buf;
  if (!io_buf.get(args[1], "io", cia::IO_SIZE + 2 * n, true)) return nullptr;
  double* io = io_buf.data();
  sv->t = io[cia::IO_PLANT_T];
  sv->q = ConstMap(io + cia::IO_SIZE, n);
  sv->v = ConstMap(io + cia::IO_SIZE + n, n);
  io[cia::IO_LENGTH] = 0.0;
  const long reason = serve_loop(
      sv->fd, sv->rx, [&](double now) { return now < io[cia::IO_DRIVES_DUE] && now < io[cia::IO_RETURN_BY]; },
      [&] { return std::min(io[cia::IO_DRIVES_DUE], io[cia::IO_RETURN_BY]); },
      [&](long size, double now) { return sv->command(size, now, io); }, &io[cia::IO_LENGTH]);
  io[cia::IO_PLANT_T] = sv->t;
  Map(io + cia::IO_SIZE, n) = sv->q;
  Map(io + cia::IO_SIZE + n, n) = sv->v;
  return PyLong_FromLong(reason);
}

}  // namespace
