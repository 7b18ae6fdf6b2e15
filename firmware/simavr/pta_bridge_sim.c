// Boots the PTA bridge's AVR build (the ELF firmware/build-avr.sh links for
// the Uno) in simavr, as an ATmega328P at 16 MHz, and talks to it over
// UART0 as the daemon would (PROTOCOLS.md "PTA bridge"). Here the Arduino
// core's start-up, millis() on Timer0, the USART at 115200 baud, the port
// registers and Timer1's PWM are the chip's, simulated cycle by cycle; the
// host build (firmware/pta_bridge/host) only stands in for them, and
// server/tests/pta_firmware.rs holds that build to the whole protocol. This
// check is about the board: it boots, answers HELLO, drives the relay pins
// and the set-point PWM, keeps its hardware watchdog fed, and drops the
// relays 300 ms of chip time after the last valid line.
//
//   pta_bridge_sim [--mhz N] [--heap-start ADDR [--stack-reserve B]] pta_bridge.elf
//
// --mhz runs the chip at another clock than the 16 MHz the ELF is built
// for (the build script's self-test: the watchdog timing must then fail).
// --heap-start is the ELF's _end (the end of the static data): the
// free RAM above it is painted before the run, and what the stack wrote
// of it is reported as the stack's high-water mark, which must stay within
// --stack-reserve bytes (the reserve the build's RAM check sets aside).
// Exits 0 when every exchange gets the reply it must; prints "FAIL: ..."
// and exits 1 on the first that does not.

#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "avr_uart.h"
#include "sim_avr.h"
#include "sim_elf.h"
#include "sim_io.h"
#include "sim_irq.h"

// ATmega328P data-space addresses (datasheet, "Register Summary": I/O
// address + 0x20) and the bits the sketch's pins map to (Uno pinout:
// D4-D6 = PD4-PD6, D9 = PB1/OC1A, D10 = PB2/OC1B).
enum {
  REG_PORTB = 0x25,
  REG_DDRD = 0x2A,
  REG_PORTD = 0x2B,
  REG_TCCR1A = 0x80,
  REG_OCR1AL = 0x88,
  REG_OCR1BL = 0x8A,
  BIT_PILOT = 4,
  BIT_ARC = 5,
  BIT_POWDER = 6,
  BIT_CURRENT = 1,  // PB1
  BIT_GAS = 2,      // PB2
  BIT_COM1A1 = 7,
  BIT_COM1B1 = 5,
};

static const uint8_t PAINT = 0xA5;

static avr_t* avr;
static double cpu_hz = 16e6;

// Bytes from the chip (UART0 TX): complete lines, each with the cycle at
// which its first byte came.
#define MAX_LINES 64
#define LINE_CAP 160
static char rx_lines[MAX_LINES][LINE_CAP];
static avr_cycle_count_t rx_line_cycle[MAX_LINES];
static int rx_count, rx_taken;
static char rx_partial[LINE_CAP];
static size_t rx_partial_len;
static avr_cycle_count_t rx_partial_cycle;

// Bytes to the chip (UART0 RX), one every BYTE_US of chip time: more than
// one character time at 115200 baud (87 us), so the USART's input FIFO
// never overflows, also on a chip clocked at half speed.
#define BYTE_US 200.0
static char tx_queue[512];
static size_t tx_len, tx_pos;
static avr_cycle_count_t tx_next, tx_last_byte_cycle;
static avr_irq_t* uart_in;

static void fail(const char* fmt, ...) {
  va_list ap;
  va_start(ap, fmt);
  printf("FAIL: ");
  vprintf(fmt, ap);
  printf("\n");
  va_end(ap);
  fflush(stdout);
  exit(1);
}

static double ms_of(avr_cycle_count_t cycles) { return (double)cycles * 1000.0 / cpu_hz; }
static avr_cycle_count_t cycles_of_ms(double ms) { return (avr_cycle_count_t)(ms * cpu_hz / 1000.0); }

static void on_uart_byte(struct avr_irq_t* irq, uint32_t value, void* param) {
  (void)irq;
  (void)param;
  char c = (char)value;
  if (rx_partial_len == 0) rx_partial_cycle = avr->cycle;
  if (c == '\n') {
    if (rx_count < MAX_LINES) {
      rx_partial[rx_partial_len] = '\0';
      memcpy(rx_lines[rx_count], rx_partial, rx_partial_len + 1);
      rx_line_cycle[rx_count] = rx_partial_cycle;
      rx_count++;
    }
    rx_partial_len = 0;
  } else if (rx_partial_len + 1 < LINE_CAP) {
    rx_partial[rx_partial_len++] = c;
  }
}

static void step(void) {
  if (tx_pos < tx_len && avr->cycle >= tx_next) {
    avr_raise_irq(uart_in, (uint8_t)tx_queue[tx_pos++]);
    tx_next = avr->cycle + cycles_of_ms(BYTE_US / 1000.0);
    if (tx_pos == tx_len) tx_last_byte_cycle = avr->cycle;
  }
  int state = avr_run(avr);
  if (state == cpu_Done || state == cpu_Crashed) {
    fail("the simulated chip stopped (state %d) at %.1f ms: the firmware crashed or hit a bad opcode", state,
         ms_of(avr->cycle));
  }
}

static uint8_t xor_of(const char* s, size_t n) {
  uint8_t x = 0;
  for (size_t i = 0; i < n; i++) x ^= (uint8_t)s[i];
  return x;
}

// Queues raw bytes for the chip.
static void send_raw(const char* bytes) {
  size_t n = strlen(bytes);
  if (tx_len + n > sizeof tx_queue) fail("harness: transmit queue full");
  memcpy(tx_queue + tx_len, bytes, n);
  tx_len += n;
}

// Queues "<body> *<xx>\n" with the right checksum.
static void send_line(const char* body) {
  char framed[160];
  snprintf(framed, sizeof framed, "%s *%02X\n", body, xor_of(body, strlen(body)));
  send_raw(framed);
}

// Runs the chip until everything queued has been sent and the next line
// has come back, at most timeout_ms of chip time; returns that line's body
// (checksum checked and stripped) and the cycle of its first byte.
static const char* next_line(double timeout_ms, avr_cycle_count_t* at) {
  avr_cycle_count_t deadline = avr->cycle + cycles_of_ms(timeout_ms);
  while (rx_taken == rx_count || tx_pos < tx_len) {
    if (avr->cycle > deadline) return NULL;
    step();
  }
  char* line = rx_lines[rx_taken];
  if (at) *at = rx_line_cycle[rx_taken];
  rx_taken++;
  size_t n = strlen(line);
  unsigned int sum;
  if (n < 4 || line[n - 4] != ' ' || line[n - 3] != '*' ||
      sscanf(line + n - 2, "%2X", &sum) != 1) {
    fail("reply '%s' has no ' *xx' checksum at its end", line);
  }
  if (sum != xor_of(line, n - 4)) fail("reply '%s' has a wrong checksum (XOR is %02X)", line, xor_of(line, n - 4));
  line[n - 4] = '\0';
  return line;
}

static void expect(const char* want, double timeout_ms, avr_cycle_count_t* at) {
  const char* got = next_line(timeout_ms, at);
  if (got == NULL) fail("no reply within %.0f ms of chip time, wanted '%s'", timeout_ms, want);
  if (strcmp(got, want) != 0) fail("got '%s', wanted '%s'", got, want);
  printf("  ok  %-48s (at %.1f ms)\n", want, ms_of(avr->cycle));
}

static int bit(uint16_t reg, int b) { return (avr->data[reg] >> b) & 1; }

static void expect_bit(const char* what, uint16_t reg, int b, int want) {
  if (bit(reg, b) != want) fail("%s is %d, must be %d", what, bit(reg, b), want);
}

static void expect_relays(int pilot, int arc, int powder) {
  expect_bit("D4 (pilot relay)", REG_PORTD, BIT_PILOT, pilot);
  expect_bit("D5 (arc relay)", REG_PORTD, BIT_ARC, arc);
  expect_bit("D6 (powder relay)", REG_PORTD, BIT_POWDER, powder);
}

int main(int argc, char** argv) {
  const char* elf = NULL;
  unsigned long heap_start = 0;
  unsigned long stack_reserve = 0;
  for (int i = 1; i < argc; i++) {
    if (strcmp(argv[i], "--mhz") == 0 && i + 1 < argc) {
      cpu_hz = atof(argv[++i]) * 1e6;
    } else if (strcmp(argv[i], "--heap-start") == 0 && i + 1 < argc) {
      heap_start = strtoul(argv[++i], NULL, 0);
    } else if (strcmp(argv[i], "--stack-reserve") == 0 && i + 1 < argc) {
      stack_reserve = strtoul(argv[++i], NULL, 0);
    } else if (argv[i][0] != '-' && elf == NULL) {
      elf = argv[i];
    } else {
      fprintf(stderr, "usage: pta_bridge_sim [--mhz N] [--heap-start ADDR [--stack-reserve B]] pta_bridge.elf\n");
      return 2;
    }
  }
  if (elf == NULL || cpu_hz <= 0) {
    fprintf(stderr, "usage: pta_bridge_sim [--mhz N] [--heap-start ADDR [--stack-reserve B]] pta_bridge.elf\n");
    return 2;
  }

  static elf_firmware_t fw;
  if (elf_read_firmware(elf, &fw) != 0) fail("cannot read %s as an AVR ELF: run firmware/build-avr.sh first", elf);
  snprintf(fw.mmcu, sizeof fw.mmcu, "atmega328p");
  fw.frequency = (uint32_t)cpu_hz;
  avr = avr_make_mcu_by_name(fw.mmcu);
  if (avr == NULL) fail("this simavr has no atmega328p core");
  avr_init(avr);
  avr->log = LOG_ERROR;
  avr_load_firmware(avr, &fw);
  avr->frequency = (uint32_t)cpu_hz;

  // No console echo and no host sleeps on an empty receiver: this harness
  // reads the bytes itself and runs as fast as it can.
  uint32_t flags = 0;
  avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
  flags &= ~(uint32_t)(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POLL_SLEEP);
  avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), on_uart_byte, NULL);
  uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);

  uint16_t ram_top = avr->ramend;
  if (heap_start) {
    if (heap_start >= ram_top) fail("--heap-start 0x%lx is past the end of RAM (0x%x)", heap_start, ram_top);
    memset(avr->data + heap_start, PAINT, ram_top + 1 - heap_start);
  }

  printf("simavr: %s as atmega328p at %.0f MHz\n", elf, cpu_hz / 1e6);

  // Power-up: the core's init() and the sketch's setup(); every relay pin
  // an output and low before the first byte is sent.
  expect("0 EVT BOOT", 200, NULL);
  expect_bit("DDRD4 (pilot pin is an output)", REG_DDRD, BIT_PILOT, 1);
  expect_bit("DDRD5 (arc pin is an output)", REG_DDRD, BIT_ARC, 1);
  expect_bit("DDRD6 (powder pin is an output)", REG_DDRD, BIT_POWDER, 1);
  expect_relays(0, 0, 0);

  send_line("1 ARC 1");
  expect("1 ERR 4 watchdog or boot: send HELLO first", 50, NULL);
  send_line("2 HELLO");
  expect("2 OK pta_bridge 1.0", 50, NULL);
  send_line("3 ARC 1");
  expect("3 ERR 5 pilot arc is off", 50, NULL);
  expect_relays(0, 0, 0);
  send_line("4 PILOT 1");
  expect("4 OK", 50, NULL);
  expect_relays(1, 0, 0);
  // Code 32 -> 5,080 mV on CURRENT_CAL -> duty round(5080 * 255 / 10000) = 130.
  send_line("5 SET CURRENT 32");
  expect("5 OK", 50, NULL);
  expect_bit("COM1A1 (PWM on D9)", REG_TCCR1A, BIT_COM1A1, 1);
  if (avr->data[REG_OCR1AL] != 130) fail("OCR1A (D9 duty) is %u after SET CURRENT 32, must be 130", avr->data[REG_OCR1AL]);
  // Code 63 is full scale: analogWrite(255) drives the pin high, no PWM.
  send_line("6 SET GAS 63");
  expect("6 OK", 50, NULL);
  expect_bit("D10 (gas set-point at full scale)", REG_PORTB, BIT_GAS, 1);
  send_line("7 ARC 1");
  expect("7 OK", 50, NULL);
  expect_relays(1, 1, 0);
  send_line("8 STATUS");
  avr_cycle_count_t last_valid_fed;
  expect("8 OK 1 1 0 32 63 0", 50, NULL);
  last_valid_fed = tx_last_byte_cycle;

  // Bad lines get an ERR and do not feed the watchdog.
  char bad[64];
  snprintf(bad, sizeof bad, "9 HB *%02X\n", (unsigned)(xor_of("9 HB", 4) ^ 0xFF));
  send_raw(bad);
  expect("9 ERR 1 checksum does not match the line", 50, NULL);
  char too_long[128];
  memset(too_long, 'A', 120);
  too_long[120] = '\n';
  too_long[121] = '\0';
  send_raw(too_long);
  expect("0 ERR 6 line too long", 100, NULL);
  expect_relays(1, 1, 0);

  // Silence: 300 ms after the last valid line every relay drops, the
  // set-points go to 0, and ARC 1 needs HELLO again. millis() ticks every
  // 1.024 ms and the reply takes a few character times, hence the window.
  avr_cycle_count_t wd_at;
  expect("0 EVT WATCHDOG", 400, &wd_at);
  double quiet_ms = ms_of(wd_at - last_valid_fed);
  printf("  watchdog fired %.1f ms after the last valid line\n", quiet_ms);
  if (quiet_ms < 298.0 || quiet_ms > 305.0) {
    fail("the watchdog fired %.1f ms after the last valid line, must be 300 ms (298-305)", quiet_ms);
  }
  expect_relays(0, 0, 0);
  expect_bit("COM1A1 (PWM on D9 after the watchdog)", REG_TCCR1A, BIT_COM1A1, 0);
  expect_bit("COM1B1 (PWM on D10 after the watchdog)", REG_TCCR1A, BIT_COM1B1, 0);
  expect_bit("D9 (current set-point after the watchdog)", REG_PORTB, BIT_CURRENT, 0);
  expect_bit("D10 (gas set-point after the watchdog)", REG_PORTB, BIT_GAS, 0);
  send_line("10 PILOT 1");
  expect("10 OK", 50, NULL);
  send_line("11 ARC 1");
  expect("11 ERR 4 watchdog or boot: send HELLO first", 50, NULL);
  last_valid_fed = tx_last_byte_cycle;
  expect_relays(1, 0, 0);

  // The next line must be the next watchdog, 300 ms on: the 250 ms AVR
  // watchdog (WDTO_250MS) did not reset the chip meanwhile, which it does
  // (a second EVT BOOT) to a sketch that stops calling wdt_reset().
  expect("0 EVT WATCHDOG", 400, &wd_at);
  quiet_ms = ms_of(wd_at - last_valid_fed);
  printf("  watchdog fired %.1f ms after the last valid line\n", quiet_ms);
  if (quiet_ms < 298.0 || quiet_ms > 305.0) {
    fail("the watchdog fired %.1f ms after the last valid line, must be 300 ms (298-305)", quiet_ms);
  }
  expect_relays(0, 0, 0);

  if (heap_start) {
    uint16_t lowest = ram_top + 1;
    for (uint16_t a = (uint16_t)heap_start; a <= ram_top; a++) {
      if (avr->data[a] != PAINT) {
        lowest = a;
        break;
      }
    }
    printf("RAM: static data ends at 0x%lx; the stack reached down to 0x%x: %u B of stack, %u B never used\n",
           heap_start, lowest, ram_top + 1 - lowest, lowest - (unsigned)heap_start);
    if (lowest == heap_start) fail("the stack wrote all of the free RAM: it may have overrun the static data");
    if (stack_reserve && (unsigned long)(ram_top + 1 - lowest) > stack_reserve) {
      fail("the stack took %u B, more than the %lu B stack reserve of the RAM check: raise STACK_RESERVE in "
           "firmware/build-avr.sh (and RAM_LIMIT falls with it) or shrink the sketch's buffers on the stack",
           ram_top + 1 - lowest, stack_reserve);
    }
  }
  printf("simavr: every exchange as the protocol says (%.0f ms of chip time)\n", ms_of(avr->cycle));
  return 0;
}
