// Host build of the PTA bridge sketch, for the conformance test
// (cell/tests/pta_firmware.rs): the few Arduino calls the sketch uses,
// on a POSIX host. Serial is stdin/stdout; every pin write is logged on
// stderr as "pin <n> <0|1>" or "pwm <n> <duty>" so the test can see the
// relays. Not used by the Arduino build (it ignores this folder).
#pragma once

#include <stddef.h>
#include <stdint.h>

#define HIGH 1
#define LOW 0
#define OUTPUT 1
#define INPUT 0

void pinMode(uint8_t pin, uint8_t mode);
void digitalWrite(uint8_t pin, uint8_t value);
void analogWrite(uint8_t pin, int duty);
unsigned long millis();

class HostSerial {
 public:
  void begin(unsigned long baud);
  int available();
  int read();
  size_t write(const uint8_t* bytes, size_t n);
  size_t print(const char* text);
};

extern HostSerial Serial;
