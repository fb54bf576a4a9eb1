// The emulated MIT motors' arithmetic, shared by virtual_bus/_mit_native.cpp (MitDeviceGroup's
// compiled way) and virtual_bus/_mit_server.hpp (the realtime plant's compiled serving loop):
// the Katz firmware's float32 field codecs, its motor law, a command's decoding and a reply's
// SocketCAN frame, on the group's state rows (virtual_bus/mit_device.py STATE_COLUMNS).
#pragma once

#include <cmath>
#include <cstdint>
#include <cstring>

namespace mit {

// consts columns
enum Const { MOTOR_ID, MASTER_ID, DIRECTION, GEAR, P_LO, P_HI, V_LO, V_HI, T_LO, T_HI, KP_LO, KP_HI, KD_LO, KD_HI,
             REPLY_LENGTH, FLAVOUR, TEMP_BYTE_6, TEMP_BYTE_7, NC };
// state columns
enum State { MODE, FAULT, TRIPPED, IN_ROUND, P_DES, V_DES, KP, KD, T_FF, LAST_CMD, ZERO, P_RAW, V, NF };

constexpr long kRoundComplete = 0x10000;
constexpr std::uint8_t kCanfdBrs = 0x01, kCanfdFdf = 0x04;
constexpr long kCanMtu = 16, kCanfdMtu = 72;

// Katz uint_to_float in float32: u * (hi - lo) / ((1 << bits) - 1) + lo.
inline __attribute__((optimize("fp-contract=off"))) double uint_to_float(unsigned u, double lo, double hi, int bits) {
  const float lo32 = static_cast<float>(lo);
  const float span = static_cast<float>(hi) - lo32;
  const float scaled = static_cast<float>(u) * span;
  return static_cast<double>(scaled / static_cast<float>((1u << bits) - 1u) + lo32);
}

// Katz float_to_uint in float32 after clamping x (finite) to [lo, hi]; truncation toward zero.
inline __attribute__((optimize("fp-contract=off"))) unsigned float_to_uint(double x, double lo, double hi, int bits) {
  x = x < lo ? lo : (x > hi ? hi : x);
  const unsigned top = (1u << bits) - 1u;
  const float lo32 = static_cast<float>(lo);
  const float span = static_cast<float>(hi) - lo32;
  const float scaled = (static_cast<float>(x) - lo32) * static_cast<float>(top);
  const unsigned code = static_cast<unsigned>(static_cast<int>(scaled / span));
  return code < top ? code : top;
}

// The firmware law at the motor with the current state, clamped to the T range (0 when off).
inline __attribute__((optimize("fp-contract=off"))) double motor_torque(const double* c, const double* s) {
  if (s[MODE] == 0.0 || s[FAULT] != 0.0) return 0.0;
  const double t = s[KP] * (s[P_DES] - (s[P_RAW] - s[ZERO])) + s[KD] * (s[V_DES] - s[V]) + s[T_FF];
  if (!std::isfinite(t)) return 0.0;
  const double low = t > c[T_LO] ? t : c[T_LO];
  return low < c[T_HI] ? low : c[T_HI];
}

inline bool is_special(const std::uint8_t* d) {
  for (int k = 0; k < 7; ++k)
    if (d[k] != 0xFF) return false;
  return d[7] >= 0xFB && d[7] <= 0xFE;
}

// Every motor in motor mode has had a command since the last completed round: start the next.
inline bool round_complete(double* state, long n) {
  bool any = false;
  for (long i = 0; i < n; ++i) {
    const double* s = state + i * NF;
    if (s[MODE] == 0.0) continue;
    if (s[IN_ROUND] == 0.0) return false;
    any = true;
  }
  if (!any) return false;
  for (long i = 0; i < n; ++i) state[i * NF + IN_ROUND] = 0.0;
  return true;
}

// drivers.mit.reply.encode_reply's bytes, in a zeroed SocketCAN frame; returns its size.
inline long write_reply(const double* c, const double* s, bool fd, std::uint8_t* out) {
  const long size = fd ? kCanfdMtu : kCanMtu;
  std::memset(out, 0, static_cast<size_t>(size));
  const std::uint32_t can_id = static_cast<std::uint32_t>(c[MASTER_ID]);
  std::memcpy(out, &can_id, 4);  // host order, as struct "=I"
  const int length = static_cast<int>(c[REPLY_LENGTH]);
  out[4] = static_cast<std::uint8_t>(length);
  out[5] = fd ? (kCanfdFdf | kCanfdBrs) : 0;
  const unsigned pu = float_to_uint(s[P_RAW] - s[ZERO], c[P_LO], c[P_HI], 16);
  const unsigned vu = float_to_uint(s[V], c[V_LO], c[V_HI], 12);
  const unsigned tu = float_to_uint(motor_torque(c, s), c[T_LO], c[T_HI], 12);
  const bool damiao = c[FLAVOUR] != 0.0;
  const unsigned fault = static_cast<unsigned>(s[FAULT]);
  const unsigned motor_id = static_cast<unsigned>(c[MOTOR_ID]);
  std::uint8_t* d = out + 8;
  if (damiao) {
    const unsigned code = fault ? fault : (s[MODE] != 0.0 ? 1u : 0u);
    d[0] = static_cast<std::uint8_t>((code << 4) | (motor_id & 0xF));
  } else {
    d[0] = static_cast<std::uint8_t>(motor_id);
  }
  d[1] = static_cast<std::uint8_t>(pu >> 8);
  d[2] = static_cast<std::uint8_t>(pu & 0xFF);
  d[3] = static_cast<std::uint8_t>(vu >> 4);
  d[4] = static_cast<std::uint8_t>(((vu & 0xF) << 4) | (tu >> 8));
  d[5] = static_cast<std::uint8_t>(tu & 0xFF);
  if (length == 8) {
    d[6] = static_cast<std::uint8_t>(c[TEMP_BYTE_6]);
    d[7] = damiao ? static_cast<std::uint8_t>(c[TEMP_BYTE_7]) : static_cast<std::uint8_t>(fault);
  }
  return size;
}

// A plain command's fields into motor row s, applied at `now` (the caller checked motor mode).
inline void apply_command(const double* c, double* s, const std::uint8_t* d, double now) {
  const unsigned p = (static_cast<unsigned>(d[0]) << 8) | d[1];
  const unsigned v = (static_cast<unsigned>(d[2]) << 4) | (d[3] >> 4);
  const unsigned kp = ((static_cast<unsigned>(d[3]) & 0xF) << 8) | d[4];
  const unsigned kd = (static_cast<unsigned>(d[5]) << 4) | (d[6] >> 4);
  const unsigned t = ((static_cast<unsigned>(d[6]) & 0xF) << 8) | d[7];
  s[P_DES] = uint_to_float(p, c[P_LO], c[P_HI], 16);
  s[V_DES] = uint_to_float(v, c[V_LO], c[V_HI], 12);
  s[KP] = uint_to_float(kp, c[KP_LO], c[KP_HI], 12);
  s[KD] = uint_to_float(kd, c[KD_LO], c[KD_HI], 12);
  s[T_FF] = uint_to_float(t, c[T_LO], c[T_HI], 12);
  s[LAST_CMD] = now;
  s[TRIPPED] = 0.0;
  s[IN_ROUND] = 1.0;
}

// Whether motor row s takes a plain command the compiled way: 8 bytes, not a special frame,
// in motor mode, and a state its reply can encode (anything else: the Python way, unchanged).
inline bool takes_command(const double* s, const std::uint8_t* d, long length) {
  return length == 8 && !is_special(d) && s[MODE] != 0.0 && std::isfinite(s[P_RAW] - s[ZERO]) &&
         std::isfinite(s[V]);
}

// Joint-side torque of motor row s (consts c).
inline double joint_torque(const double* c, const double* s) { return c[DIRECTION] * motor_torque(c, s) * c[GEAR]; }

// The arm's joint-side state as motor row s reads it.
inline void publish(const double* c, double* s, double q, double dq) {
  s[P_RAW] = c[DIRECTION] * q * c[GEAR];
  s[V] = c[DIRECTION] * dq * c[GEAR];
}

}  // namespace mit
