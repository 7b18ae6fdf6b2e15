// Host runner of the sketch: setup(), then loop() forever (see Arduino.h).
#include "Arduino.h"

#include <poll.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include <unistd.h>

void setup();
void loop();

HostSerial Serial;

static unsigned long long start_ms;

static unsigned long long now_ms() {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (unsigned long long)ts.tv_sec * 1000ULL + (unsigned long long)(ts.tv_nsec / 1000000L);
}

unsigned long millis() { return (unsigned long)(now_ms() - start_ms); }

void pinMode(uint8_t, uint8_t) {}

void digitalWrite(uint8_t pin, uint8_t value) {
  fprintf(stderr, "pin %u %u\n", pin, value ? 1u : 0u);
  fflush(stderr);
}

void analogWrite(uint8_t pin, int duty) {
  fprintf(stderr, "pwm %u %d\n", pin, duty);
  fflush(stderr);
}

void HostSerial::begin(unsigned long) {}

int HostSerial::available() {
  struct pollfd p = {0, POLLIN, 0};
  if (poll(&p, 1, 0) <= 0) return 0;
  if (p.revents & (POLLIN | POLLHUP)) return 1;
  return 0;
}

int HostSerial::read() {
  unsigned char c;
  ssize_t n = ::read(0, &c, 1);
  if (n <= 0) exit(0);  // the test closed the link
  return c;
}

size_t HostSerial::write(const uint8_t* bytes, size_t n) {
  size_t done = fwrite(bytes, 1, n, stdout);
  fflush(stdout);
  return done;
}

size_t HostSerial::print(const char* text) {
  size_t done = fputs(text, stdout) >= 0 ? 1 : 0;
  fflush(stdout);
  return done;
}

int main() {
  start_ms = now_ms();
  setup();
  for (;;) {
    loop();
    usleep(200);
  }
}
