// PTA bridge: host <-> Eutronic GAP 3000 X14 connector (PROTOCOLS.md "PTA
// bridge"; thesis §4.4). Arduino Uno / Nano (ATmega328P, 16 MHz, 2 KiB RAM).
//
//   host -> bridge   <seq> <CMD> [arg] *<xx>\n
//   bridge -> host   <seq> OK [data] *<xx>\n
//                    <seq> ERR <code> <text> *<xx>\n
//                    0 EVT <name> [data] *<xx>\n      (unsolicited)
//
// xx = XOR of every byte before " *", two hex digits. seq 1-65535, 0 is for
// events. Commands: HELLO, HB, SET CURRENT n, SET GAS n (n 0-63), PILOT 0|1,
// ARC 0|1, POWDER 0|1, STATUS. No valid line for 300 ms: every relay off,
// set-points 0, "EVT WATCHDOG"; after WATCHDOG or BOOT, ARC 1 is refused
// until HELLO. A bad line gets ERR and changes nothing.
//
// The same logic, line for line, is the Rust simulator in
// server/src/hardware/torch/sim.rs; keep the two in step.

#include <avr/pgmspace.h>
#include <avr/wdt.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

// ---------------------------------------------------------------- wiring
// Relay driver inputs (active high, pull-down resistors on the board keep
// them off while the MCU is in reset or its pins are still inputs).
const uint8_t PIN_PILOT = 4;
const uint8_t PIN_ARC = 5;
const uint8_t PIN_POWDER = 6;
// Set-points: PWM (Timer1, pins 9 and 10) -> RC low-pass -> op-amp with a
// gain of 2 -> optocoupled 0-10 V analog inputs of the supply.
const uint8_t PIN_CURRENT = 9;
const uint8_t PIN_GAS = 10;

const unsigned long WATCHDOG_MS = 300;
const uint8_t MAX_CODE = 63;
const uint8_t MAX_LINE = 96;  // as protocol::MAX_LINE in the Rust driver
const char VERSION[] = "pta_bridge 1.0";

// Error codes (as protocol::err in the Rust driver).
const uint8_t ERR_CHECKSUM = 1;
const uint8_t ERR_UNKNOWN = 2;
const uint8_t ERR_ARGUMENT = 3;
const uint8_t ERR_NOT_ARMED = 4;
const uint8_t ERR_NO_PILOT = 5;
const uint8_t ERR_TOO_LONG = 6;

// ---------------------------------------------------------------- calibration
// Code -> output millivolts at the supply's analog input, one piecewise-
// linear curve per set-point, measured with a voltmeter on the installed
// board (the supply reads 0-10 V as 0-100 % of its range). Points: codes
// strictly increasing from 0 to 63. The host's config.toml says what a code
// means in amperes and l/min; this table only makes the volts right.
struct CalPoint {
  uint8_t code;
  uint16_t millivolts;
};
const CalPoint CURRENT_CAL[] PROGMEM = {{0, 0}, {32, 5080}, {63, 10000}};
const CalPoint GAS_CAL[] PROGMEM = {{0, 0}, {63, 10000}};
// Full-scale output (PWM duty 255) after the gain-2 amplifier.
const uint16_t FULL_SCALE_MV = 10000;

uint16_t codeToMillivolts(const CalPoint* table, uint8_t points, uint8_t code) {
  CalPoint a, b;
  memcpy_P(&a, &table[0], sizeof a);
  for (uint8_t i = 1; i < points; i++) {
    memcpy_P(&b, &table[i], sizeof b);
    if (code <= b.code) {
      long span = (long)b.code - a.code;
      long mv = a.millivolts + ((long)b.millivolts - a.millivolts) * ((long)code - a.code) / span;
      return (uint16_t)mv;
    }
    a = b;
  }
  return a.millivolts;
}

uint8_t millivoltsToDuty(uint16_t mv) {
  if (mv >= FULL_SCALE_MV) return 255;
  return (uint8_t)(((uint32_t)mv * 255UL + FULL_SCALE_MV / 2) / FULL_SCALE_MV);
}

// ---------------------------------------------------------------- state
bool pilotOn = false, arcOn = false, powderOn = false;
uint8_t currentCode = 0, gasCode = 0;
bool tripped = true;         // after BOOT or WATCHDOG, until HELLO
bool quietReported = false;  // WATCHDOG sent for this quiet period
unsigned long lastValidMs = 0;

char line[MAX_LINE + 1];
uint8_t lineLen = 0;
bool lineTooLong = false;

void applyOutputs() {
  // Arc off is written first and on last, so no ordering of the three
  // writes ever has the arc without the pilot.
  if (!arcOn) digitalWrite(PIN_ARC, LOW);
  digitalWrite(PIN_PILOT, pilotOn ? HIGH : LOW);
  digitalWrite(PIN_POWDER, powderOn ? HIGH : LOW);
  if (arcOn) digitalWrite(PIN_ARC, HIGH);
  analogWrite(PIN_CURRENT, millivoltsToDuty(codeToMillivolts(
      CURRENT_CAL, sizeof CURRENT_CAL / sizeof CURRENT_CAL[0], currentCode)));
  analogWrite(PIN_GAS, millivoltsToDuty(codeToMillivolts(
      GAS_CAL, sizeof GAS_CAL / sizeof GAS_CAL[0], gasCode)));
}

void dropOutputs() {
  arcOn = false;
  pilotOn = false;
  powderOn = false;
  currentCode = 0;
  gasCode = 0;
  tripped = true;
  applyOutputs();
}

// ---------------------------------------------------------------- framing
uint8_t xorOf(const char* s, uint8_t n) {
  uint8_t x = 0;
  for (uint8_t i = 0; i < n; i++) x ^= (uint8_t)s[i];
  return x;
}

// Sends "<seq> <body> *<xx>\n".
void sendFrame(uint16_t seq, const char* body) {
  char out[MAX_LINE + 8];
  int n = snprintf(out, sizeof out, "%u %s", seq, body);
  if (n < 0) return;
  if (n >= (int)sizeof out) n = sizeof out - 1;
  uint8_t x = xorOf(out, (uint8_t)n);
  char tail[6];
  snprintf(tail, sizeof tail, " *%02X\n", x);
  Serial.write((const uint8_t*)out, n);
  Serial.print(tail);
}

void sendError(uint16_t seq, uint8_t code, const char* text) {
  char body[48];
  snprintf(body, sizeof body, "ERR %u %s", code, text);
  sendFrame(seq, body);
}

int hexDigit(char c) {
  if (c >= '0' && c <= '9') return c - '0';
  if (c >= 'A' && c <= 'F') return c - 'A' + 10;
  if (c >= 'a' && c <= 'f') return c - 'a' + 10;
  return -1;
}

// The leading number of a line (to number an ERR reply), 0 if none.
uint16_t leadingSeq(const char* s) {
  char* end;
  unsigned long v = strtoul(s, &end, 10);
  return (end != s && v <= 65535UL) ? (uint16_t)v : 0;
}

// "0"/"1" -> 0/1, anything else -> -1.
int parseFlag(const char* w) {
  if (w == NULL || w[1] != '\0') return -1;
  if (w[0] == '0') return 0;
  if (w[0] == '1') return 1;
  return -1;
}

// ---------------------------------------------------------------- commands
void execute(uint16_t seq, char* words[], uint8_t count) {
  const char* cmd = words[0];
  char body[48];
  if (count == 1 && strcmp(cmd, "HELLO") == 0) {
    tripped = false;
    snprintf(body, sizeof body, "OK %s", VERSION);
    sendFrame(seq, body);
  } else if (count == 1 && strcmp(cmd, "HB") == 0) {
    sendFrame(seq, "OK");
  } else if (count == 1 && strcmp(cmd, "STATUS") == 0) {
    snprintf(body, sizeof body, "OK %u %u %u %u %u %u", pilotOn, arcOn, powderOn,
             currentCode, gasCode, tripped);
    sendFrame(seq, body);
  } else if (count == 3 && strcmp(cmd, "SET") == 0 &&
             (strcmp(words[1], "CURRENT") == 0 || strcmp(words[1], "GAS") == 0)) {
    char* end;
    unsigned long n = strtoul(words[2], &end, 10);
    if (*words[2] == '\0' || *end != '\0' || n > MAX_CODE) {
      sendError(seq, ERR_ARGUMENT, "missing or bad argument");
      return;
    }
    if (words[1][0] == 'C') currentCode = (uint8_t)n; else gasCode = (uint8_t)n;
    applyOutputs();
    sendFrame(seq, "OK");
  } else if (count == 2 && (strcmp(cmd, "PILOT") == 0 || strcmp(cmd, "ARC") == 0 ||
                            strcmp(cmd, "POWDER") == 0)) {
    int on = parseFlag(words[1]);
    if (on < 0) {
      sendError(seq, ERR_ARGUMENT, "missing or bad argument");
      return;
    }
    if (cmd[0] == 'P' && cmd[1] == 'I') {
      pilotOn = on;
      if (!on) arcOn = false;  // the transferred arc cannot burn without it
    } else if (cmd[0] == 'A') {
      if (on && tripped) {
        sendError(seq, ERR_NOT_ARMED, "watchdog or boot: send HELLO first");
        return;
      }
      if (on && !pilotOn) {
        sendError(seq, ERR_NO_PILOT, "pilot arc is off");
        return;
      }
      arcOn = on;
    } else {
      powderOn = on;
    }
    applyOutputs();
    sendFrame(seq, "OK");
  } else {
    sendError(seq, ERR_UNKNOWN, "unknown command");
  }
}

// One complete line (NUL-terminated, LF dropped).
void handleLine(char* s, uint8_t n) {
  if (n > 0 && s[n - 1] == '\r') s[--n] = '\0';
  if (n == 0) return;
  // Checksum: the last " *xx".
  if (n < 4 || s[n - 4] != ' ' || s[n - 3] != '*' || hexDigit(s[n - 2]) < 0 ||
      hexDigit(s[n - 1]) < 0) {
    sendError(leadingSeq(s), ERR_CHECKSUM, "no ' *xx' checksum at the end of the line");
    return;
  }
  uint8_t got = (uint8_t)(hexDigit(s[n - 2]) * 16 + hexDigit(s[n - 1]));
  uint8_t bodyLen = n - 4;
  if (got != xorOf(s, bodyLen)) {
    sendError(leadingSeq(s), ERR_CHECKSUM, "checksum does not match the line");
    return;
  }
  s[bodyLen] = '\0';
  char* words[5];
  uint8_t count = 0;
  for (char* w = strtok(s, " "); w != NULL && count < 5; w = strtok(NULL, " ")) {
    words[count++] = w;
  }
  char* end;
  unsigned long seq = count ? strtoul(words[0], &end, 10) : 0;
  if (count == 0 || *end != '\0' || seq > 65535UL) {
    sendError(0, ERR_CHECKSUM, "no sequence number at the start of the line");
    return;
  }
  if (count < 2) {
    sendError((uint16_t)seq, ERR_UNKNOWN, "unknown command");
    return;
  }
  // Only a valid line feeds the watchdog.
  lastValidMs = millis();
  quietReported = false;
  execute((uint16_t)seq, words + 1, count - 1);
}

// ---------------------------------------------------------------- main
void setup() {
  // A hung sketch resets the MCU; at reset every pin is an input and the
  // pull-downs hold every relay off.
  wdt_enable(WDTO_250MS);
  pinMode(PIN_PILOT, OUTPUT);
  pinMode(PIN_ARC, OUTPUT);
  pinMode(PIN_POWDER, OUTPUT);
  pinMode(PIN_CURRENT, OUTPUT);
  pinMode(PIN_GAS, OUTPUT);
  dropOutputs();
  Serial.begin(115200);
  lastValidMs = millis();
  sendFrame(0, "EVT BOOT");
}

void loop() {
  wdt_reset();
  while (Serial.available() > 0) {
    char c = (char)Serial.read();
    if (c == '\n') {
      if (lineTooLong) {
        sendError(0, ERR_TOO_LONG, "line too long");
      } else {
        line[lineLen] = '\0';
        handleLine(line, lineLen);
      }
      lineLen = 0;
      lineTooLong = false;
    } else if (lineLen < MAX_LINE) {
      line[lineLen++] = c;
    } else {
      lineTooLong = true;
    }
  }
  // millis() wraps after 49 days; unsigned subtraction stays right.
  if (!quietReported && millis() - lastValidMs >= WATCHDOG_MS) {
    quietReported = true;
    dropOutputs();
    sendFrame(0, "EVT WATCHDOG");
  }
}
