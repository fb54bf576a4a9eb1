// What the compiled serving loops of the realtime plants share (_mit_server.hpp, _cia402_server.hpp;
// included by _arm_native.cpp, which defines Plant and Buffer): the hub's datagram layout, the
// clock, the arm's RK4 hold, the send, and the loop that waits for and hands out datagrams.
#pragma once

#include <poll.h>
#include <sys/socket.h>
#include <time.h>

#include <cerrno>
#include <cstdint>
#include <cstring>

namespace {

// why a serve returned to Python
enum Reason { SERVE_TIMER, SERVE_DATAGRAM, SERVE_NONFINITE };

constexpr long kRxCan = 32, kRxCanfd = 88, kTrailer = 16;  // hub datagrams: frame + RX trailer
constexpr std::uint32_t kEffFlag = 0x80000000u, kRtrFlag = 0x40000000u, kErrFlag = 0x20000000u, kEcho = 0x1;

double monotonic() {
  timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return static_cast<double>(ts.tv_sec) + static_cast<double>(ts.tv_nsec) * 1e-9;  // time.monotonic()
}

// ArmPlant.advance(tau, duration) from (q, v) at plant time t with the plant's RK4 sub-steps, into
// (q, v); false if it became non-finite (nothing committed then, as there). The caller moves t.
bool hold_rk4(Plant& p, Vector& q, Vector& v, const Vector& tau, double t, double duration, double substep) {
  if (duration == 0.0) return true;
  const double steps = std::ceil(duration / substep - 1e-9);
  const Py_ssize_t n_sub = steps < 1.0 ? 1 : static_cast<Py_ssize_t>(steps);
  const double h = duration / static_cast<double>(n_sub);
  p.q = q;
  p.v = v;
  p.stage_inputs(tau.data(), t, h, n_sub);
  p.rk4(n_sub, h);
  if (!p.q.allFinite() || !p.v.allFinite()) return false;
  q = p.q;
  v = p.v;
  return true;
}

// One datagram to the hub: HubBus.send without a timeout (wait while the socket buffer is full).
bool send_datagram(int fd, const std::uint8_t* frame, long size) {
  for (;;) {
    if (send(fd, frame, static_cast<size_t>(size), MSG_DONTWAIT | MSG_NOSIGNAL) == size) return true;
    if (errno != EAGAIN && errno != EWOULDBLOCK && errno != EINTR) return false;
    pollfd out{fd, POLLOUT, 0};
    Py_BEGIN_ALLOW_THREADS
    poll(&out, 1, -1);
    Py_END_ALLOW_THREADS
  }
}

// What a compiled server did with one datagram: answered it, left it for Python (unchanged), or
// answered it and found the arm non-finite.
enum Taken { LEFT, TAKEN, TAKEN_NONFINITE };

// The serving loop of both compiled plants: `timers(now)` first (false: Python's turn), then the
// next datagram from the hub's socket into rx, handed to `take(size, now)`; while none comes, a
// wait in ppoll until `wake()` (monotonic). Returns SERVE_TIMER (a timer, or a signal: Python
// runs its handlers), SERVE_DATAGRAM (with *length the size of the datagram left in rx for
// Python; with *length 0 the socket failed or the hub went away, which Python's recv raises,
// naming it) or SERVE_NONFINITE (take found the arm non-finite).
template <typename Timers, typename Wake, typename Take>
long serve_loop(int fd, std::uint8_t* rx, Timers timers, Wake wake, Take take, double* length) {
  for (;;) {
    const double now = monotonic();
    if (!timers(now)) return SERVE_TIMER;
    const ssize_t size = recv(fd, rx, 256, MSG_DONTWAIT);
    if (size < 0 && (errno == EAGAIN || errno == EWOULDBLOCK)) {
      const double left = wake() - now > 0.0 ? wake() - now : 0.0;
      timespec timeout{static_cast<time_t>(left), static_cast<long>((left - std::floor(left)) * 1e9)};
      pollfd in{fd, POLLIN, 0};
      int ready;
      Py_BEGIN_ALLOW_THREADS
      ready = ppoll(&in, 1, &timeout, nullptr);
      Py_END_ALLOW_THREADS
      if (ready < 0) return SERVE_TIMER;
      continue;
    }
    if (size <= 0) return SERVE_DATAGRAM;
    const Taken taken = take(static_cast<long>(size), monotonic());
    if (taken == TAKEN_NONFINITE) return SERVE_NONFINITE;
    if (taken == LEFT) {
      *length = static_cast<double>(size);
      return SERVE_DATAGRAM;
    }
  }
}

bool hold_view(PyObject* obj, Py_buffer& view, const char* name, Py_ssize_t bytes, bool doubles) {
  const int flags = PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE | (doubles ? PyBUF_FORMAT : 0);
  if (PyObject_GetBuffer(obj, &view, flags) != 0) return false;
  if ((doubles && (view.itemsize != 8 || view.format == nullptr || std::strcmp(view.format, "d") != 0)) ||
      view.len != bytes) {
    PyErr_Format(PyExc_ValueError, "%s must be %s of %zd bytes", name, doubles ? "float64" : "a buffer", bytes);
    return false;
  }
  return true;
}

// The servers' optional answer_delay_s argument: None (no ready times) or a finite delay >= 0,
// after which each answer is ready (`stamps` then true).
bool answer_delay_arg(PyObject* arg, double& delay, bool& stamps) {
  stamps = false;
  if (arg == Py_None) return true;
  if (!finite_number(arg, "answer_delay_s", delay)) return false;
  if (delay < 0.0) {
    PyErr_Format(PyExc_ValueError, "answer_delay_s must be >= 0, got %g", delay);
    return false;
  }
  stamps = true;
  return true;
}

// The servers' optional trace argument: None, or a float64 array of rows of 4 held in `view`
// (the caller keeps a reference to the object).
bool trace_arg(PyObject* arg, Py_buffer& view, double*& trace, long& rows) {
  if (arg == Py_None) return true;
  if (PyObject_GetBuffer(arg, &view, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE | PyBUF_FORMAT) != 0) return false;
  if (view.itemsize != 8 || std::strcmp(view.format, "d") != 0 || view.len % 32 != 0) {
    PyErr_SetString(PyExc_ValueError, "trace must be a float64 array of rows of 4");
    return false;
  }
  trace = static_cast<double*>(view.buf);
  rows = static_cast<long>(view.len / 32);
  return true;
}

}  // namespace
