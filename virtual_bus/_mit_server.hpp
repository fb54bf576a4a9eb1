// The realtime MIT plant's compiled serving loop (included by _arm_native.cpp, which defines
// Plant and Buffer; Python side: virtual_bus/mit_server.py).
//
// Why: at 1-1.6 kHz the plant emulator wakes for every command (three per cycle) and for the
// arm's catch-ups, on two CPUs it shares with the hub and the controller. A wake that runs
// Python touches a large working set (interpreter, objects, NumPy) that the other processes
// evicted meanwhile, and that, more than the arithmetic, was the plant's CPU. Here a wake reads
// the hub's datagram, and for a plain command to a motor in motor mode does what
// Emulator._handle_mit_realtime and MitDeviceGroup.handle do for it, in the same order and
// arithmetic: the held torques, the arm predicted to the frame's arrival, the command applied,
// the reply sent; at a complete round the exact integration of its spans; with no frames, the
// catch-ups to the wall clock. Anything else (another frame, a control message, a drive timer,
// a scheduled event, a long catch-up) returns to Python, after integrating the spans, with the
// datagram left in the receive buffer: the Python way handles it, on the same state.
//
//   mit_server(model, consts, state, fd, rx, substep_s, predict_max_s, catch_up_s, catch_up_max_s, trace,
//              answer_delay_s) -> capsule
//       answer_delay_s: None, or each reply goes out with its ready time (wire.TX_TRAILER): the
//       command's end-of-frame stamp plus this (MitDeviceGroup.answer_delay_s);
//       trace: None, or a float64 array k × 4 that gets a row per event, for tests to replay them
//       the Python way: (TRACE_FRAME, wall time, the 8 data bytes as the third value's bits, CAN id),
//       (TRACE_CATCH_UP, wall time, 0, 0), (TRACE_FLUSH, wall time, 0, 0): the spans integrated at a
//       return.
//   mit_serve(server, io) -> reason (SERVE_TIMER, SERVE_DATAGRAM, SERVE_NONFINITE)
// io (float64, IO_SIZE + 2n): the scalars below, then the arm's q and dq; read on entry, the
// arm, catch-up, drives' due, seq and clock fields written back, the counters added to.
// IO_WATCHDOG_S: the motors' command watchdog (<= 0: none, as in lockstep); IO_WATCHDOG_IDLE_S:
// when MitDeviceGroup.poll looks again with no watchdog running.
#pragma once

#include <poll.h>
#include <sys/socket.h>
#include <time.h>

#include <cerrno>
#include <cstdint>
#include <vector>

#include "_mit_motors.hpp"
#include "_plant_server.hpp"

namespace {

constexpr const char* kServerCapsule = "virtual_bus._arm_native.mit_server";

// io scalars
enum Io { IO_T0, IO_RETURN_BY, IO_DRIVES_DUE, IO_STOP_AT_T, IO_CATCH_UP_AT, IO_SEQ, IO_PLANT_T, IO_DROPS,
          IO_FRAMES, IO_FRAMES_TX, IO_TX_ERRORS, IO_ROUNDS, IO_LAST_RX, IO_LENGTH, IO_CATCH_UPS, IO_TRACED,
          IO_WATCHDOG_S, IO_WATCHDOG_IDLE_S, IO_SIZE };
enum TraceEvent { TRACE_FRAME, TRACE_CATCH_UP, TRACE_FLUSH };

struct MitServer {
  Plant* plant = nullptr;
  PyObject* model = nullptr;  // strong references: the arrays stay alive and in place
  PyObject* consts_obj = nullptr;
  PyObject* state_obj = nullptr;
  PyObject* rx_obj = nullptr;
  PyObject* trace_obj = nullptr;
  Py_buffer consts_view{}, state_view{}, rx_view{}, trace_view{};
  double* trace = nullptr;
  long trace_rows = 0;
  const double* consts = nullptr;
  double* state = nullptr;
  std::uint8_t* rx = nullptr;
  long n = 0;
  int fd = -1;
  double substep = 0.0, predict_max = 0.0, catch_up = 0.0, catch_up_max = 0.0;
  bool stamps = false;  // replies carry their ready time: the command's stamp + answer_delay
  double answer_delay = 0.0;
  std::vector<int> index = std::vector<int>(2048, -1);  // standard id -> motor
  // the spans answered from predictions and not integrated yet: end times and held torques
  std::vector<double> span_end;
  std::vector<Vector> span_tau;
  Vector q, v, held, q_pred, v_pred;
  double t = 0.0, t_pred = 0.0;  // the arm's integrated time; the last prediction's
  std::uint8_t reply[mit::kCanfdMtu + 8] = {};  // the frame, then its ready time (f64)

  ~MitServer() {
    for (Py_buffer* view : {&consts_view, &state_view, &rx_view, &trace_view})
      if (view->obj != nullptr) PyBuffer_Release(view);
    Py_XDECREF(model);
    Py_XDECREF(consts_obj);
    Py_XDECREF(state_obj);
    Py_XDECREF(rx_obj);
    Py_XDECREF(trace_obj);
  }

  void note(double* io, TraceEvent event, double now, const std::uint8_t* data = nullptr, std::uint32_t id = 0) {
    const long row = static_cast<long>(io[IO_TRACED]);
    if (trace == nullptr || row >= trace_rows) return;
    double* r = trace + 4 * row;
    r[0] = static_cast<double>(event);
    r[1] = now;
    r[2] = 0.0;
    r[3] = static_cast<double>(id);
    if (data != nullptr) std::memcpy(&r[2], data, 8);
    io[IO_TRACED] = static_cast<double>(row + 1);
  }

  const double* c(long i) const { return consts + i * mit::NC; }
  double* s(long i) const { return state + i * mit::NF; }

  void held_torques() {
    for (long i = 0; i < n; ++i) held[i] = mit::joint_torque(c(i), s(i));
  }

  void publish(const Vector& qq, const Vector& vv) {
    for (long i = 0; i < n; ++i) mit::publish(c(i), s(i), qq[i], vv[i]);
  }

  bool hold(const Vector& tau, double duration) { return hold_rk4(*plant, q, v, tau, t, duration, substep); }

  // Emulator._flush_spans: each span integrated on the torques that held over it (advance_to).
  bool flush() {
    if (span_end.empty()) return true;
    for (size_t k = 0; k < span_end.size(); ++k) {
      const double duration = span_end[k] - t;
      if (!hold(span_tau[k], duration > 0.0 ? duration : 0.0)) return false;
      t = span_end[k];  // as advance_to: the span's end, exactly
    }
    span_end.clear();
    publish(q, v);
    return true;
  }

  // The arm predicted to plant time `at` from the last prediction (or the integrated arm),
  // on the torques held since: a span to integrate once the round is complete.
  void predict_to(double at) {
    const bool first = span_end.empty();
    const double from = first ? t : t_pred;
    held_torques();
    if (!(at > from)) return;
    Plant& p = *plant;
    p.q = first ? q : q_pred;
    p.v = first ? v : v_pred;
    p.predict(from, at - from, held.data(), Map(q_pred.data(), n), Map(v_pred.data(), n));
    span_end.push_back(at);
    if (span_tau.size() < span_end.size()) span_tau.emplace_back(n);
    span_tau[span_end.size() - 1] = held;
    t_pred = at;
    publish(q_pred, v_pred);
  }

  bool send_reply(long size) { return send_datagram(fd, reply, size); }

  // One datagram of `size` bytes in rx at wall time `now`: answered here, or left for Python
  // (then nothing changed); TAKEN_NONFINITE: answered, and the round's integration failed.
  Taken command(long size, double now, double* io) {
    if (size != kRxCan && size != kRxCanfd) return LEFT;
    std::uint32_t can_id, rx_flags, seq;
    std::memcpy(&can_id, rx, 4);
    std::memcpy(&rx_flags, rx + size - kTrailer + 8, 4);
    std::memcpy(&seq, rx + size - kTrailer + 12, 4);
    if ((rx_flags & kEcho) || (can_id & (kEffFlag | kRtrFlag | kErrFlag))) return LEFT;
    const int i = index[can_id & 0x7FF];
    const long length = rx[4];
    if (i < 0 || length > 8 || !mit::takes_command(s(i), rx + 8, length)) return LEFT;
    const double at = now - io[IO_T0];
    if (at - t > predict_max || at >= io[IO_STOP_AT_T]) return LEFT;  // integrate first: Python
    const std::uint32_t last = static_cast<std::uint32_t>(io[IO_SEQ]);
    io[IO_DROPS] += static_cast<double>(static_cast<std::uint32_t>(seq - last - 1u));
    io[IO_SEQ] = static_cast<double>(seq);
    note(io, TRACE_FRAME, now, rx + 8, can_id);
    predict_to(at);
    mit::apply_command(c(i), s(i), rx + 8, now);
    long reply_size = mit::write_reply(c(i), s(i), size == kRxCanfd, reply);
    if (stamps) {  // HubBus.send_raw(..., ready_at=msg.timestamp + answer_delay_s)
      double ready;
      std::memcpy(&ready, rx + size - kTrailer, 8);
      ready += answer_delay;
      std::memcpy(reply + reply_size, &ready, 8);
      reply_size += 8;
    }
    io[send_reply(reply_size) ? IO_FRAMES_TX : IO_TX_ERRORS] += 1.0;
    io[IO_FRAMES] += 1.0;
    io[IO_LAST_RX] = now;
    io[IO_CATCH_UP_AT] = now + catch_up;
    if (mit::round_complete(state, n)) {
      io[IO_ROUNDS] += 1.0;
      if (!flush()) return TAKEN_NONFINITE;
    }
    return TAKEN;
  }

  // The drives' timers when due: MitDeviceGroup.poll where it trips nothing, i.e. the next
  // watchdog due (a command moved it) into IO_DRIVES_DUE; false: a watchdog trips (Python's).
  bool drives_due_at(double now, double* io) const {
    const double watchdog = io[IO_WATCHDOG_S];
    double next = INFINITY;
    if (watchdog > 0.0) {
      for (long i = 0; i < n; ++i) {
        const double* row = s(i);
        if (row[mit::MODE] == 0.0 || row[mit::TRIPPED] != 0.0) continue;
        const double due = row[mit::LAST_CMD] + watchdog;
        if (now >= due) return false;
        next = due < next ? due : next;
      }
    }
    io[IO_DRIVES_DUE] = next < INFINITY ? next : now + io[IO_WATCHDOG_IDLE_S];
    return true;
  }

  // Emulator._idle's catch-up, when due; false: Python's to do (an event, a long span).
  bool catch_up_at(double now, double* io, bool& nonfinite) {
    const double target = now - io[IO_T0];
    if (target >= io[IO_STOP_AT_T] || target - (span_end.empty() ? t : t_pred) >= catch_up_max) return false;
    note(io, TRACE_CATCH_UP, now);
    io[IO_CATCH_UP_AT] = now + catch_up;
    if (!flush()) {
      nonfinite = true;
      return false;
    }
    if (target > t) {
      held_torques();
      if (!hold(held, target - t)) {
        nonfinite = true;
        return false;
      }
      t += target - t;
    }
    publish(q, v);
    io[IO_CATCH_UPS] += 1.0;
    return true;
  }
};

MitServer* server_of(PyObject* capsule) {
  return static_cast<MitServer*>(PyCapsule_GetPointer(capsule, kServerCapsule));
}

void destroy_server(PyObject* capsule) {
  delete static_cast<MitServer*>(PyCapsule_GetPointer(capsule, kServerCapsule));
}

PyObject* py_mit_server(PyObject*, PyObject* const* args, Py_ssize_t nargs) {
  if (nargs != 11) {
    PyErr_SetString(PyExc_TypeError, "mit_server(model, consts, state, fd, rx, substep_s, predict_max_s, "
                                     "catch_up_s, catch_up_max_s, trace, answer_delay_s)");
    return nullptr;
  }
  Plant* plant = plant_of(args[0]);
  if (plant == nullptr) return nullptr;
  auto server = std::make_unique<MitServer>();
  MitServer& sv = *server;
  sv.plant = plant;
  sv.n = plant->n;
  const long n = sv.n;
  if (!hold_view(args[1], sv.consts_view, "consts", n * mit::NC * 8, true) ||
      !hold_view(args[2], sv.state_view, "state", n * mit::NF * 8, true) ||
      !hold_view(args[4], sv.rx_view, "rx", 256, false))
    return nullptr;
  Py_INCREF(args[0]);
  sv.model = args[0];
  for (int k : {1, 2, 4}) Py_INCREF(args[k]);
  sv.consts_obj = args[1];
  sv.state_obj = args[2];
  sv.rx_obj = args[4];
  sv.consts = static_cast<const double*>(sv.consts_view.buf);
  sv.state = static_cast<double*>(sv.state_view.buf);
  sv.rx = static_cast<std::uint8_t*>(sv.rx_view.buf);
  sv.fd = static_cast<int>(PyLong_AsLong(args[3]));
  if (sv.fd == -1 && PyErr_Occurred()) return nullptr;
  if (!finite_number(args[5], "substep_s", sv.substep) || !finite_number(args[6], "predict_max_s", sv.predict_max) ||
      !finite_number(args[7], "catch_up_s", sv.catch_up) || !finite_number(args[8], "catch_up_max_s", sv.catch_up_max))
    return nullptr;
  if (!answer_delay_arg(args[10], sv.answer_delay, sv.stamps)) return nullptr;
  if (!(sv.substep > 0.0) || sv.fd < 0) {
    PyErr_Format(PyExc_ValueError, "need substep_s > 0 and a socket, got %g, fd %d", sv.substep, sv.fd);
    return nullptr;
  }
  for (long i = 0; i < n; ++i) {
    const double id = sv.c(i)[mit::MOTOR_ID];
    if (!(id >= 1.0 && id <= 0x7FF) || sv.index[static_cast<int>(id)] >= 0) {
      PyErr_Format(PyExc_ValueError, "motor %ld: id %g is not a free standard id", i, id);
      return nullptr;
    }
    sv.index[static_cast<int>(id)] = static_cast<int>(i);
  }
  if (!trace_arg(args[9], sv.trace_view, sv.trace, sv.trace_rows)) return nullptr;
  if (sv.trace != nullptr) {
    Py_INCREF(args[9]);
    sv.trace_obj = args[9];
  }
  for (Vector* vec : {&sv.q, &sv.v, &sv.held, &sv.q_pred, &sv.v_pred}) vec->setZero(n);
  PyObject* capsule = PyCapsule_New(server.get(), kServerCapsule, destroy_server);
  if (capsule != nullptr) server.release();
  return capsule;
}

PyObject* py_mit_serve(PyObject*, PyObject* const* args, Py_ssize_t nargs) {
  if (nargs != 2) {
    PyErr_SetString(PyExc_TypeError, "mit_serve(server, io)");
    return nullptr;
  }
  MitServer* sv = server_of(args[0]);
  if (sv == nullptr) return nullptr;
  const long n = sv->n;
  Buffer io_buf;
  if (!io_buf.get(args[1], "io", IO_SIZE + 2 * n, true)) return nullptr;
  double* io = io_buf.data();
  sv->t = io[IO_PLANT_T];
  sv->q = ConstMap(io + IO_SIZE, n);
  sv->v = ConstMap(io + IO_SIZE + n, n);
  sv->span_end.clear();
  io[IO_LENGTH] = 0.0;
  bool nonfinite = false;
  const long reason = serve_loop(
      sv->fd, sv->rx,
      [&](double now) {
        if (now >= io[IO_CATCH_UP_AT] && !sv->catch_up_at(now, io, nonfinite)) return false;
        return !((now >= io[IO_DRIVES_DUE] && !sv->drives_due_at(now, io)) || now >= io[IO_RETURN_BY]);
      },
      [&] { return std::min(std::min(io[IO_CATCH_UP_AT], io[IO_DRIVES_DUE]), io[IO_RETURN_BY]); },
      [&](long size, double now) { return sv->command(size, now, io); }, &io[IO_LENGTH]);
  if (reason == SERVE_NONFINITE) nonfinite = true;
  if (!sv->span_end.empty()) sv->note(io, TRACE_FLUSH, monotonic());
  if (!nonfinite && !sv->flush()) nonfinite = true;
  io[IO_PLANT_T] = sv->t;
  Map(io + IO_SIZE, n) = sv->q;
  Map(io + IO_SIZE + n, n) = sv->v;
  return PyLong_FromLong(nonfinite ? static_cast<long>(SERVE_NONFINITE) : reason);
}

}  // namespace
