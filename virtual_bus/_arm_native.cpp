// Compiled sub-step loops of virtual_bus.arm.ArmPlant (optional; the Python loops are the fallback).
//
// Why: a 1 ms hold is 40 ABA calls (RK4) or 19 (AB4) at 0.1 ms sub-steps, and in Python the
// arithmetic between the calls costs more than the calls. Here the same stages on Pinocchio's
// own ABA (header-only: this module's own copy) run without returning to Python, and so does
// the stage inputs' τ − D(t), for no disturbance or ISMC.md's (other disturbances keep the
// Python loops). The Pinocchio model is rebuilt from the Python model's joints, placements,
// inertias, armature and gravity (virtual_bus.arm_native.describe), so no C++ object crosses
// the boundary and the module does not link against the installed Pinocchio libraries.
//
// Functions (all arrays C-contiguous float64; errors raise ValueError):
//   model(kinds: str, params: buffer, gravity: buffer) -> capsule
//       kinds: comma-separated Pinocchio joint short names (JointModelRZ, ...), one per joint;
//       params: 30 numbers per joint: parent, rotation (9, row-major), translation (3), axis (3),
//       mass, lever (3), rotational inertia about the centre of mass (9), armature;
//       gravity: 6 numbers (linear, angular).
//   disturbance(model, amplitude, omega, phase, step_torque, step_time) -> None
//       ISMC.md's D_i(t) = amplitude·sin(omega_i·t + phase_i) + step_torque·[t ≥ step_time]
//       (virtual_bus.disturbance.ScenarioDisturbance), subtracted from τ at every stage instant.
//   aba(model, q, v, tau, out) -> None                        one ABA, for tests
//   rk4(model, q, v, tau, t0, h, n_sub, out) -> finite        classical RK4, n_sub sub-steps of h
//   ab4(model, q, v, tau, t0, h, n_sub, out) -> finite        RK4 for three sub-steps, then AB4
//       τ held from t0; out: 2 × n, the final [q, v]; the result says whether it is finite.
//   predict(model, q, v, tau, t0, span, out) -> finite      the arm `span` after (q, v) on τ:
//       accelerations at both ends (the far one at the Taylor-predicted state) taken to vary
//       linearly (virtual_bus.mit_realtime: the realtime MIT answers), numpy's order of operations.
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <memory>
#include <sstream>
#include <string>
#include <utility>
#include <vector>

#include <pinocchio/multibody.hpp>
#include <pinocchio/algorithm/aba.hpp>

#include "_py_buffer.hpp"

namespace {

constexpr const char* kCapsule = "virtual_bus._arm_native.model";
constexpr Py_ssize_t kParamsPerJoint = 30;

using Vector = Eigen::VectorXd;
using Map = Eigen::Map<Eigen::VectorXd>;
using ConstMap = Eigen::Map<const Eigen::VectorXd>;

struct Plant {
  pinocchio::Model model;
  pinocchio::Data data;
  int n;
  Vector a1, a2, a3, a4, qs, vs, q, v;
  std::vector<Vector> hist_v, hist_a;  // Adams–Bashforth ring, four slots
  std::vector<double> u;               // τ − D at the 2·n_sub + 1 stage instants, row-major
  bool disturbed = false;
  double amplitude = 0.0, step_torque = 0.0, step_time = 0.0;
  Vector omega, phase;

  explicit Plant(const pinocchio::Model& m)
      : model(m), data(m), n(static_cast<int>(m.nv)), a1(n), a2(n), a3(n), a4(n), qs(n), vs(n), q(n), v(n),
        hist_v(4, Vector(n)), hist_a(4, Vector(n)) {}

  // u rows: τ − D(t0 + j·h/2), j = 0..2·n_sub, in numpy's order of operations
  // (ScenarioDisturbance.inputs_into: times·ω + φ, sin, ·amplitude, + step, τ − that).
  void stage_inputs(const double* tau, double t0, double h, Py_ssize_t n_sub) {
    const Py_ssize_t rows = 2 * n_sub + 1;
    u.resize(static_cast<size_t>(rows * n));
    const double half = 0.5 * h;
    for (Py_ssize_t j = 0; j < rows; ++j) {
      double* row = u.data() + j * n;
      if (!disturbed) {
        std::copy(tau, tau + n, row);
        continue;
      }
      const double t = t0 + half * static_cast<double>(j);
      const double step = t >= step_time ? step_torque : 0.0;
      for (int i = 0; i < n; ++i) row[i] = tau[i] - (amplitude * std::sin(t * omega[i] + phase[i]) + step);
    }
  }

  ConstMap row(Py_ssize_t j) const { return ConstMap(u.data() + j * n, n); }

  template <typename U>
  const Vector& accel(const Vector& qq, const Vector& vv, const U& u) {
    return pinocchio::aba(model, data, qq, vv, u, pinocchio::Convention::LOCAL);
  }

  // One classical RK4 sub-step of q̈ = ABA(q, q̇, u), u at the start, middle and end; a1 is
  // left holding the first stage (AB4 keeps it as f at the sub-step's start).
  void rk4_substep(const ConstMap& u0, const ConstMap& um, const ConstMap& u1, double h) {
    const double hh = 0.5 * h, h2_4 = 0.25 * h * h, h2_2 = 0.5 * h * h, h2_6 = h * h / 6.0, h6 = h / 6.0;
    a1 = accel(q, v, u0);
    qs = q + hh * v;
    vs = v + hh * a1;
    a2 = accel(qs, vs, um);
    qs = q + hh * v + h2_4 * a1;
    vs = v + hh * a2;
    a3 = accel(qs, vs, um);
    qs = q + h * v + h2_2 * a2;
    vs = v + h * a3;
    a4 = accel(qs, vs, u1);
    q += h * v + h2_6 * (a1 + a2 + a3);
    v += h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4);
  }

  // The arm `span` after (q, v) on τ held from t0: accelerations at both ends (the far one at the
  // Taylor-predicted state) taken to vary linearly, numpy's order of operations (predict()).
  void predict(double t0, double span, const double* tau, Map q_out, Map v_out) {
    stage_inputs(tau, t0, 2.0 * span, 1);  // τ − D at t0, t0 + span (and t0 + 2·span)
    a1 = accel(q, v, row(0));
    qs = q + span * (v + (0.5 * span) * a1);
    vs = v + span * a1;
    a2 = accel(qs, vs, row(1));
    q_out = q + span * (v + (span / 6.0) * (2.0 * a1 + a2));
    v_out = v + (0.5 * span) * (a1 + a2);
  }

  void rk4(Py_ssize_t n_sub, double h) {
    for (Py_ssize_t k = 0; k < n_sub; ++k) rk4_substep(row(2 * k), row(2 * k + 1), row(2 * k + 2), h);
  }

  // RK4 for the first three sub-steps (their first stages start the history), then
  // x += h/24 (55 f_k − 59 f_k−1 + 37 f_k−2 − 9 f_k−3) with f = (q̇, q̈): one ABA per sub-step.
  void ab4(Py_ssize_t n_sub, double h) {
    const Py_ssize_t start = n_sub < 3 ? n_sub : 3;
    for (Py_ssize_t k = 0; k < start; ++k) {
      hist_v[k] = v;
      rk4_substep(row(2 * k), row(2 * k + 1), row(2 * k + 2), h);
      hist_a[k] = a1;
    }
    const double w0 = h * 55.0 / 24.0, w1 = h * -59.0 / 24.0, w2 = h * 37.0 / 24.0, w3 = h * -9.0 / 24.0;
    for (Py_ssize_t k = start; k < n_sub; ++k) {
      const int s0 = static_cast<int>(k % 4), s1 = (s0 + 3) % 4, s2 = (s0 + 2) % 4, s3 = (s0 + 1) % 4;
      hist_v[s0] = v;
      hist_a[s0] = accel(q, v, row(2 * k));
      q += w0 * hist_v[s0] + w1 * hist_v[s1] + w2 * hist_v[s2] + w3 * hist_v[s3];
      v += w0 * hist_a[s0] + w1 * hist_a[s1] + w2 * hist_a[s2] + w3 * hist_a[s3];
    }
  }
};

Plant* plant_of(PyObject* capsule) {
  return static_cast<Plant*>(PyCapsule_GetPointer(capsule, kCapsule));  // sets TypeError if not ours
}

void destroy(PyObject* capsule) {
  delete static_cast<Plant*>(PyCapsule_GetPointer(capsule, kCapsule));
}

bool joint_model(const std::string& kind, const double* axis, pinocchio::JointModel& out) {
  using namespace pinocchio;
  const Eigen::Vector3d a(axis[0], axis[1], axis[2]);
  if (kind == "JointModelRX") out = JointModelRX();
  else if (kind == "JointModelRY") out = JointModelRY();
  else if (kind == "JointModelRZ") out = JointModelRZ();
  else if (kind == "JointModelPX") out = JointModelPX();
  else if (kind == "JointModelPY") out = JointModelPY();
  else if (kind == "JointModelPZ") out = JointModelPZ();
  else if (kind == "JointModelRevoluteUnaligned") out = JointModelRevoluteUnaligned(a);
  else if (kind == "JointModelPrismaticUnaligned") out = JointModelPrismaticUnaligned(a);
  else return false;
  return true;
}

PyObject* py_model(PyObject*, PyObject* const* args, Py_ssize_t nargs) {
  if (nargs != 3 || !PyUnicode_Check(args[0])) {
    PyErr_SetString(PyExc_TypeError, "model(kinds: str, params, gravity)");
    return nullptr;
  }
  const char* kinds_text = PyUnicode_AsUTF8(args[0]);
  if (kinds_text == nullptr) return nullptr;
  std::vector<std::string> kinds;
  std::stringstream split(kinds_text);
  for (std::string item; std::getline(split, item, ',');) kinds.push_back(item);
  const Py_ssize_t n = static_cast<Py_ssize_t>(kinds.size());
  Buffer params, gravity;
  if (n < 1) {
    PyErr_SetString(PyExc_ValueError, "the model needs at least one joint");
    return nullptr;
  }
  if (!params.get(args[1], "params", n * kParamsPerJoint, false) || !gravity.get(args[2], "gravity", 6, false))
    return nullptr;
  pinocchio::Model model;
  for (Py_ssize_t j = 0; j < n; ++j) {
    const double* p = params.data() + j * kParamsPerJoint;
    const double parent = p[0];
    if (!(parent >= 0.0 && parent <= static_cast<double>(j) && parent == std::floor(parent))) {
      PyErr_Format(PyExc_ValueError, "joint %zd: parent %g is not an earlier joint", j + 1, parent);
      return nullptr;
    }
    pinocchio::JointModel joint;
    if (!joint_model(kinds[j], p + 13, joint)) {
      PyErr_Format(PyExc_ValueError, "joint %zd: unsupported joint type %s", j + 1, kinds[j].c_str());
      return nullptr;
    }
    Eigen::Matrix3d rotation, inertia;
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) {
        rotation(r, c) = p[1 + 3 * r + c];
        inertia(r, c) = p[20 + 3 * r + c];
      }
    const pinocchio::SE3 placement(rotation, Eigen::Vector3d(p[10], p[11], p[12]));
    const auto id = model.addJoint(static_cast<pinocchio::JointIndex>(parent), joint, placement,
                                   "joint" + std::to_string(j + 1));
    model.appendBodyToJoint(id, pinocchio::Inertia(p[16], Eigen::Vector3d(p[17], p[18], p[19]), inertia),
                            pinocchio::SE3::Identity());
    model.armature[model.joints[id].idx_v()] = p[29];
  }
  const double* g = gravity.data();
  model.gravity = pinocchio::Motion(Eigen::Vector3d(g[0], g[1], g[2]), Eigen::Vector3d(g[3], g[4], g[5]));
  auto plant = std::make_unique<Plant>(model);
  PyObject* capsule = PyCapsule_New(plant.get(), kCapsule, destroy);
  if (capsule != nullptr) plant.release();
  return capsule;
}

// Common argument checks: model, q and v (n each), τ (n), out (the last argument).
struct Call {
  Plant* plant = nullptr;
  Buffer q, v, tau, out;
};

bool parse(PyObject* const* args, Py_ssize_t nargs, Py_ssize_t expected, Py_ssize_t out_rows, Call& call) {
  if (nargs != expected) {
    PyErr_Format(PyExc_TypeError, "expected %zd arguments, got %zd", expected, nargs);
    return false;
  }
  call.plant = plant_of(args[0]);
  if (call.plant == nullptr) return false;
  const Py_ssize_t n = call.plant->n;
  return call.q.get(args[1], "q", n, false) && call.v.get(args[2], "v", n, false) &&
         call.tau.get(args[3], "tau", n, false) && call.out.get(args[nargs - 1], "out", out_rows * n, true);
}

bool finite_number(PyObject* arg, const char* name, double& value) {
  value = PyFloat_AsDouble(arg);
  if (value == -1.0 && PyErr_Occurred()) return false;
  if (!std::isfinite(value)) {
    PyErr_Format(PyExc_ValueError, "%s must be finite, got %g", name, value);
    return false;
  }
  return true;
}

// t0, h > 0 and n_sub >= 1 of rk4/ab4; loads q, v and the stage inputs into the plant.
bool start_hold(PyObject* const* args, Call& call, Py_ssize_t& n_sub, double& h) {
  double t0 = 0.0;
  if (!finite_number(args[4], "t0", t0) || !finite_number(args[5], "h", h)) return false;
  n_sub = PyLong_AsSsize_t(args[6]);
  if (n_sub == -1 && PyErr_Occurred()) return false;
  if (!(h > 0.0) || n_sub < 1) {
    PyErr_Format(PyExc_ValueError, "need h > 0 and n_sub >= 1, got h=%g, n_sub=%zd", h, n_sub);
    return false;
  }
  Plant& p = *call.plant;
  p.q = ConstMap(call.q.data(), p.n);
  p.v = ConstMap(call.v.data(), p.n);
  p.stage_inputs(call.tau.data(), t0, h, n_sub);
  return true;
}

PyObject* finish(Call& call) {
  Plant& p = *call.plant;
  Map out(call.out.data(), 2 * p.n);
  out.head(p.n) = p.q;
  out.tail(p.n) = p.v;
  return PyBool_FromLong(out.allFinite() ? 1 : 0);
}

PyObject* py_disturbance(PyObject*, PyObject* const* args, Py_ssize_t nargs) {
  if (nargs != 6) {
    PyErr_SetString(PyExc_TypeError, "disturbance(model, amplitude, omega, phase, step_torque, step_time)");
    return nullptr;
  }
  Plant* p = plant_of(args[0]);
  if (p == nullptr) return nullptr;
  Buffer omega, phase;
  double amplitude = 0.0, step_torque = 0.0, step_time = 0.0;
  if (!finite_number(args[1], "amplitude", amplitude) || !omega.get(args[2], "omega", p->n, false) ||
      !phase.get(args[3], "phase", p->n, false) || !finite_number(args[4], "step_torque", step_torque) ||
      !finite_number(args[5], "step_time", step_time))
    return nullptr;
  p->omega = ConstMap(omega.data(), p->n);
  p->phase = ConstMap(phase.data(), p->n);
  p->amplitude = amplitude;
  p->step_torque = step_torque;
  p->step_time = step_time;
  p->disturbed = true;
  Py_RETURN_NONE;
}

PyObject* py_aba(PyObject*, PyObject* const* args, Py_ssize_t nargs) {
  Call call;
  if (!parse(args, nargs, 5, 1, call)) return nullptr;
  Plant& p = *call.plant;
  p.q = ConstMap(call.q.data(), p.n);
  p.v = ConstMap(call.v.data(), p.n);
  Map(call.out.data(), p.n) = p.accel(p.q, p.v, ConstMap(call.tau.data(), p.n));
  Py_RETURN_NONE;
}

// rk4(...) and ab4(...): the hold's arguments checked and loaded, the sub-steps, the result.
template <void (Plant::*Integrate)(Py_ssize_t, double)>
PyObject* py_hold(PyObject*, PyObject* const* args, Py_ssize_t nargs) {
  Call call;
  Py_ssize_t n_sub = 0;
  double h = 0.0;
  if (!parse(args, nargs, 8, 2, call) || !start_hold(args, call, n_sub, h)) return nullptr;
  (call.plant->*Integrate)(n_sub, h);
  return finish(call);
}

PyObject* py_predict(PyObject*, PyObject* const* args, Py_ssize_t nargs) {
  Call call;
  double t0 = 0.0, span = 0.0;
  if (!parse(args, nargs, 7, 2, call) || !finite_number(args[4], "t0", t0) || !finite_number(args[5], "span", span))
    return nullptr;
  Plant& p = *call.plant;
  p.q = ConstMap(call.q.data(), p.n);
  p.v = ConstMap(call.v.data(), p.n);
  Map out(call.out.data(), 2 * p.n);
  p.predict(t0, span, call.tau.data(), Map(call.out.data(), p.n), Map(call.out.data() + p.n, p.n));
  return PyBool_FromLong(out.allFinite() ? 1 : 0);
}

}  // namespace

#include "_mit_server.hpp"
#include "_cia402_server.hpp"

namespace {

// C++ exceptions (Pinocchio's argument checks, allocation) become ValueError / MemoryError.
template <PyObject* (*F)(PyObject*, PyObject* const*, Py_ssize_t)>
PyObject* guarded(PyObject* self, PyObject* const* args, Py_ssize_t nargs) {
  try {
    return F(self, args, nargs);
  } catch (const std::bad_alloc&) {
    return PyErr_NoMemory();
  } catch (const std::exception& err) {
    PyErr_SetString(PyExc_ValueError, err.what());
    return nullptr;
  }
}

#define HIL_METHOD(name, fn, doc) \
  {name, reinterpret_cast<PyCFunction>(reinterpret_cast<void (*)()>(guarded<fn>)), METH_FASTCALL, doc}

PyMethodDef kMethods[] = {
    HIL_METHOD("model", py_model,
               "model(kinds, params, gravity) -> capsule: a Pinocchio model rebuilt from its description"),
    HIL_METHOD("disturbance", py_disturbance,
               "disturbance(model, amplitude, omega, phase, step_torque, step_time): ISMC.md's D(t)"),
    HIL_METHOD("aba", py_aba,
               "aba(model, q, v, tau, out): one forward-dynamics call (for tests)"),
    HIL_METHOD("rk4", py_hold<&Plant::rk4>,
               "rk4(model, q, v, tau, t0, h, n_sub, out) -> finite: classical RK4 over the sub-steps"),
    HIL_METHOD("ab4", py_hold<&Plant::ab4>,
               "ab4(model, q, v, tau, t0, h, n_sub, out) -> finite: RK4 for three sub-steps, then Adams-Bashforth 4"),
    HIL_METHOD("predict", py_predict,
               "predict(model, q, v, tau, t0, span, out) -> finite: the arm span later, accelerations linear"),
    HIL_METHOD("mit_server", py_mit_server,
               "mit_server(model, consts, state, fd, rx, substep_s, predict_max_s, catch_up_s, catch_up_max_s, trace, "
               "answer_delay_s) -> "
               "capsule: the realtime MIT plant's compiled serving loop (see _mit_server.hpp)"),
    HIL_METHOD("mit_serve", py_mit_serve,
               "mit_serve(server, io) -> reason: serve plain commands and catch-ups until Python's turn"),
    HIL_METHOD("cia_server", py_cia_server,
               "cia_server(model, consts, state, keeps, fd, rx, substep_s, period_s, lag_max_s, trace, answer_delay_s) "
               "-> capsule: the realtime CiA 402 plant's compiled serving loop (see _cia402_server.hpp)"),
    HIL_METHOD("cia_serve", py_cia_serve,
               "cia_serve(server, io) -> reason: serve the steady state's RPDOs and SYNCs until Python's turn"),
    {nullptr, nullptr, 0, nullptr}};

PyModuleDef kModule = {PyModuleDef_HEAD_INIT, "_arm_native",
                       "Compiled RK4 / AB4 sub-step loops on Pinocchio's ABA (see virtual_bus/arm_native.py).", -1,
                       kMethods};

}  // namespace

PyMODINIT_FUNC PyInit__arm_native() {
  PyObject* module = PyModule_Create(&kModule);
  if (module == nullptr) return nullptr;
  const std::pair<const char*, long> constants[] = {
      {"IO_T0", IO_T0}, {"IO_RETURN_BY", IO_RETURN_BY}, {"IO_DRIVES_DUE", IO_DRIVES_DUE},
      {"IO_STOP_AT_T", IO_STOP_AT_T}, {"IO_CATCH_UP_AT", IO_CATCH_UP_AT}, {"IO_SEQ", IO_SEQ},
      {"IO_PLANT_T", IO_PLANT_T}, {"IO_DROPS", IO_DROPS}, {"IO_FRAMES", IO_FRAMES}, {"IO_FRAMES_TX", IO_FRAMES_TX},
      {"IO_TX_ERRORS", IO_TX_ERRORS}, {"IO_ROUNDS", IO_ROUNDS}, {"IO_LAST_RX", IO_LAST_RX},
      {"IO_LENGTH", IO_LENGTH}, {"IO_CATCH_UPS", IO_CATCH_UPS}, {"IO_TRACED", IO_TRACED},
      {"IO_WATCHDOG_S", IO_WATCHDOG_S}, {"IO_WATCHDOG_IDLE_S", IO_WATCHDOG_IDLE_S},
      {"TRACE_FRAME", TRACE_FRAME}, {"TRACE_CATCH_UP", TRACE_CATCH_UP}, {"TRACE_FLUSH", TRACE_FLUSH},
      {"IO_SIZE", IO_SIZE}, {"SERVE_TIMER", SERVE_TIMER}, {"SERVE_DATAGRAM", SERVE_DATAGRAM},
      {"SERVE_NONFINITE", SERVE_NONFINITE}, {"MIT_NC", mit::NC}, {"MIT_NF", mit::NF},
      // the compiled CiA 402 loop's layouts (_cia402_server.hpp), as virtual_bus/cia402_server.py reads them
      {"CIA_NC", cia::NC}, {"CIA_NF", cia::NF}, {"CIA_SLOT", cia::SLOT}, {"CIA_RPDO0", cia::RPDO0},
      {"CIA_TPDO0", cia::TPDO0}, {"CIA_NODE_ID", cia::NODE_ID}, {"CIA_COUNTS_PER_RAD", cia::COUNTS_PER_RAD},
      {"CIA_RATED_NM", cia::RATED_NM}, {"CIA_GEAR", cia::GEAR}, {"CIA_MAX_TORQUE", cia::MAX_TORQUE},
      {"CIA_STATUSWORD", cia::STATUSWORD}, {"CIA_MODE_DISPLAY", cia::MODE_DISPLAY}, {"CIA_ERROR_CODE", cia::ERROR_CODE},
      {"CIA_ERROR_REGISTER", cia::ERROR_REGISTER}, {"CIA_SYNC_OVERFLOW", cia::SYNC_OVERFLOW},
      {"CIA_P_COB", cia::P_COB}, {"CIA_P_ENABLED", cia::P_ENABLED}, {"CIA_P_TRANS", cia::P_TRANS},
      {"CIA_P_NBYTES", cia::P_NBYTES}, {"CIA_P_SYNC_START", cia::P_SYNC_START}, {"CIA_P_NFIELDS", cia::P_NFIELDS},
      {"CIA_P_FIELD0", cia::P_FIELD0}, {"CIA_CONTROLWORD", cia::CONTROLWORD},
      {"CIA_PREVIOUS_CONTROLWORD", cia::PREVIOUS_CONTROLWORD}, {"CIA_TARGET", cia::TARGET},
      {"CIA_APPLIED", cia::APPLIED}, {"CIA_POSITION", cia::POSITION}, {"CIA_VELOCITY", cia::VELOCITY},
      {"CIA_SYNC_COUNT", cia::SYNC_COUNT}, {"CIA_STARTED0", cia::STARTED0}, {"CIA_RPDO_TIME0", cia::RPDO_TIME0},
      {"CIA_LATCH_ORDER0", cia::LATCH_ORDER0}, {"CIA_LATCH_LEN0", cia::LATCH_LEN0},
      {"CIA_LATCH_DATA0", cia::LATCH_DATA0}, {"CIA_IO_T0", cia::IO_T0}, {"CIA_IO_RETURN_BY", cia::IO_RETURN_BY},
      {"CIA_IO_DRIVES_DUE", cia::IO_DRIVES_DUE}, {"CIA_IO_STOP_AT_T", cia::IO_STOP_AT_T}, {"CIA_IO_SEQ", cia::IO_SEQ},
      {"CIA_IO_PLANT_T", cia::IO_PLANT_T}, {"CIA_IO_DROPS", cia::IO_DROPS}, {"CIA_IO_FRAMES", cia::IO_FRAMES},
      {"CIA_IO_FRAMES_TX", cia::IO_FRAMES_TX}, {"CIA_IO_TX_ERRORS", cia::IO_TX_ERRORS},
      {"CIA_IO_TRIGGERS", cia::IO_TRIGGERS}, {"CIA_IO_LAST_RX", cia::IO_LAST_RX}, {"CIA_IO_LENGTH", cia::IO_LENGTH},
      {"CIA_IO_TRACED", cia::IO_TRACED}, {"CIA_IO_CYCLE_START", cia::IO_CYCLE_START}, {"CIA_IO_SIZE", cia::IO_SIZE}};
  for (const auto& [name, value] : constants) {
    if (PyModule_AddIntConstant(module, name, value) != 0) {
      Py_DECREF(module);
      return nullptr;
    }
  }
  return module;
}
