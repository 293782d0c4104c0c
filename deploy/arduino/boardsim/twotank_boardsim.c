// twotank_boardsim.c -- the rig's Arduino Mega 2560 in simavr: the compiled firmware (.elf) runs
// unmodified, its UART0 on a pseudo-terminal, its ADC0/ADC1 fed and its pin-9 PWM duty and its
// digital outputs (pins 22 and 23: tank 1's outlet valve, the inflow into tank 2) read back by the
// plant process that started this harness (agents/rig/boardsim.py), over stdin/stdout.
//
// Built by ../build-boardsim.sh against libsimavr 1.6 (Debian: simavr libsimavr-dev libelf-dev).
//
//   twotank_boardsim --elf FW.elf [--link PATH] [--mcu atmega2560] [--freq-hz 16000000]
//                    [--avcc-mv 5000] [--tick-us 10000] [--speed 1.0]
//
// Time: the AVR runs in chunks of 100 us of simulated time, paced to the wall clock (`--speed`
// simulated seconds per wall second; 0 = as fast as the host allows). A harness that falls behind
// the wall clock by more than 20 ms does not run the debt off in a burst (the firmware would see
// time compressed): the debt is dropped and counted as slip, so the board is then slower than real
// time, as a loaded host makes it. Bytes from the pty enter the UART at most one chunk late, one at
// a time at the line's rate (see feed_uart). Bytes out are stamped when the firmware writes them
// to UDR0 (the wire then takes one byte time).
//
// The pipe protocol, one ASCII line per message (times in us of simulated time since start; wall
// and CPU in us since start):
//   stdin  (plant -> board)  "a MV0 MV1"  ADC0, ADC1 input voltages, mV (0..AVCC)
//                            "u" unplug (pty closed, link removed; the MCU keeps running)
//                            "g" plug in (a new pty, linked at the same path)
//                            "r" reset the MCU (power-on reset: the firmware boots again)
//                            "q" or end of file: stop
//   stdout (board -> plant)  "pty PATH"                    a pty is open at PATH
//                            "unplugged T"
//                            "reset T"
//                            "t T DUTY WALL CPU SLIP"      a tick every --tick-us (DUTY 0..255)
//                            "d T DUTY"                    pin 9's duty changed (within 100 us)
//                            "o T BITS"                    the digital outputs changed (within 100 us):
//                                                          bit 0 pin 22 (valve), bit 1 pin 23 (inflow)
//                            "tx T HEX" / "rx T HEX"       bytes out of / into the UART, hex
//                            "end T WALL CPU SLIP"          last line
// Errors go to stderr; exit status 0 after "q", EOF, SIGTERM or SIGINT, 1 on bad arguments or a
// firmware that cannot be loaded, 3 if the simulated MCU crashed.

#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <getopt.h>
#include <poll.h>
#include <pty.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "sim_avr.h"
#include "sim_elf.h"
#include "sim_irq.h"
#include "avr_adc.h"
#include "avr_uart.h"

// ATmega2560 registers (data-space addresses, datasheet / avr-libc iom2560.h) behind Arduino pin 9:
// PH6 = OC2B, Timer2 channel B, which the Arduino core runs in 8-bit phase-correct PWM.
enum { R_TCCR2A = 0xB0, R_OCR2B = 0xB4, R_DDRH = 0x101, R_PORTH = 0x102 };
enum { PH6 = 1 << 6, COM2B_SHIFT = 4 };
// Arduino pins 22 and 23 (the digital outputs of PROTOCOL.md v2) are PA0 and PA1.
enum { R_DDRA = 0x21, R_PORTA = 0x22, PA_OUTPUTS = 0x03 };

#define CHUNK_US 100
#define SLIP_LIMIT_NS 20000000LL
#define TXBUF 4096
#define RXBUF 8192

static avr_t *avr;
static volatile sig_atomic_t stop_flag;
static int pty_master = -1, pty_slave = -1;
static char pty_path[128], link_path[1024];
static uint8_t txbuf[TXBUF];
static size_t tx_len;
static uint8_t rxq[RXBUF];      // bytes from the pty not yet in the UART
static size_t rxq_head, rxq_len;
static uint8_t rx_fed[RXBUF];   // bytes fed into the UART during this chunk (for the "rx" line)
static size_t rx_fed_len;
static uint64_t rx_fed_us;
static int xon;
static avr_irq_t *uart_in, *adc_in[2];

static void on_signal(int sig) { (void)sig; stop_flag = 1; }

static int64_t mono_ns(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static int64_t cpu_ns(void) {
  struct timespec ts;
  clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &ts);
  return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static uint64_t sim_us(void) { return avr->cycle / (avr->frequency / 1000000); }

static void hex_line(const char *tag, uint64_t t_us, const uint8_t *b, size_t n) {
  static const char H[] = "0123456789abcdef";
  printf("%s %llu ", tag, (unsigned long long)t_us);
  for (size_t i = 0; i < n; i++) { putchar(H[b[i] >> 4]); putchar(H[b[i] & 15]); }
  putchar('\n');
}

// --- the pseudo-terminal ------------------------------------------------------------------------

static void pty_close(void) {
  if (pty_master < 0) return;
  if (link_path[0]) {
    char target[sizeof pty_path];
    ssize_t n = readlink(link_path, target, sizeof target - 1);
    if (n >= 0) { target[n] = 0; if (!strcmp(target, pty_path)) unlink(link_path); }
  }
  close(pty_master);
  close(pty_slave);
  pty_master = pty_slave = -1;
  rxq_len = 0;
}

static int pty_open(void) {
  if (openpty(&pty_master, &pty_slave, pty_path, NULL, NULL) < 0) {
    fprintf(stderr, "twotank_boardsim: openpty: %s\n", strerror(errno));
    return -1;
  }
  struct termios t;
  tcgetattr(pty_slave, &t);
  cfmakeraw(&t);                 // no echo, no line editing before the host configures the port
  tcsetattr(pty_slave, TCSANOW, &t);
  fcntl(pty_master, F_SETFL, fcntl(pty_master, F_GETFL) | O_NONBLOCK);
  if (link_path[0]) {            // atomic: the host never sees a half-made link
    char tmp[sizeof link_path + 32];
    snprintf(tmp, sizeof tmp, "%s.tmp%d", link_path, (int)getpid());
    unlink(tmp);
    if (symlink(pty_path, tmp) < 0 || rename(tmp, link_path) < 0) {
      fprintf(stderr, "twotank_boardsim: cannot link %s -> %s: %s\n", link_path, pty_path, strerror(errno));
      unlink(tmp);
      return -1;
    }
  }
  printf("pty %s\n", pty_path);
  fflush(stdout);
  return 0;
}

// --- UART0 <-> pty ------------------------------------------------------------------------------

static void on_uart_out(avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq; (void)param;
  if (tx_len < TXBUF) txbuf[tx_len++] = (uint8_t)value;
}

// One byte at a time, when simavr's receive fifo is empty (it raises XON when the firmware has read
// the last byte): the bytes reach the firmware at the line's rate, each a byte time after the one
// before, and the "rx" line's time is that of the batch's last byte to within a byte time.
static void feed_uart(void) {
  if (!xon || rxq_len == 0) return;
  uint8_t b = rxq[rxq_head];
  rxq_head = (rxq_head + 1) % RXBUF;
  rxq_len--;
  if (rx_fed_len < RXBUF) rx_fed[rx_fed_len++] = b;
  rx_fed_us = sim_us();
  xon = 0;                       // until the firmware has taken it
  avr_raise_irq(uart_in, b);
}

static void on_xon(avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq; (void)value; (void)param;
  xon = 1;
  feed_uart();
}

static void on_xoff(avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq; (void)param;
  if (value) xon = 0;
}

static void uart_flags(void) {   // no stdio echo of the firmware's output, no usleep in UCSRA polls
  uint32_t f = 0;
  avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &f);
  f &= ~(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POLL_SLEEP);
  avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &f);
}

static void pump_io(void) {
  if (tx_len) {
    if (pty_master >= 0) {       // what does not fit is lost, as on a UART nobody reads
      ssize_t n = write(pty_master, txbuf, tx_len);
      (void)n;
    }
    hex_line("tx", sim_us(), txbuf, tx_len);
    tx_len = 0;
  }
  if (pty_master >= 0 && rxq_len < RXBUF) {
    uint8_t b[512];
    size_t room = RXBUF - rxq_len;
    ssize_t n = read(pty_master, b, room < sizeof b ? room : sizeof b);
    for (ssize_t i = 0; i < n; i++) {
      rxq[(rxq_head + rxq_len) % RXBUF] = b[i];
      rxq_len++;
    }
  }
  feed_uart();
  if (rx_fed_len) {
    hex_line("rx", rx_fed_us, rx_fed, rx_fed_len);
    rx_fed_len = 0;
  }
}

// --- pin 9 --------------------------------------------------------------------------------------

static int duty(void) {          // 0..255: the fraction of the PWM period pin 9 is high, x255
  uint8_t com = (avr->data[R_TCCR2A] >> COM2B_SHIFT) & 3;
  uint8_t ocr = avr->data[R_OCR2B];
  if (com == 2) return ocr;      // non-inverting (analogWrite 1..254)
  if (com == 3) return 255 - ocr;
  if (!(avr->data[R_DDRH] & PH6)) return 0;       // an input: the pull-down holds the enable low
  return (avr->data[R_PORTH] & PH6) ? 255 : 0;    // analogWrite 0 / 255 are digitalWrite
}

// --- pins 22, 23 ---------------------------------------------------------------------------------

static int outputs(void) {       // bit i: pin 22 + i drives its output high (an input: the pull-down holds it low)
  return avr->data[R_DDRA] & avr->data[R_PORTA] & PA_OUTPUTS;
}

// --- the plant's commands -----------------------------------------------------------------------

static void do_reset(void) {
  avr_reset(avr);
  uart_flags();
  xon = 0;
  printf("reset %llu\n", (unsigned long long)sim_us());
}

static void command(char *line) {
  unsigned mv0, mv1;
  switch (line[0]) {
    case 'a':
      if (sscanf(line + 1, "%u %u", &mv0, &mv1) == 2) {
        avr_raise_irq(adc_in[0], mv0);
        avr_raise_irq(adc_in[1], mv1);
      } else fprintf(stderr, "twotank_boardsim: bad command %s\n", line);
      break;
    case 'u':
      if (pty_master >= 0) { pty_close(); printf("unplugged %llu\n", (unsigned long long)sim_us()); }
      break;
    case 'g':
      if (pty_master < 0 && pty_open() < 0) stop_flag = 1;
      break;
    case 'r': do_reset(); break;
    case 'q': stop_flag = 1; break;
    default: fprintf(stderr, "twotank_boardsim: unknown command %s\n", line);
  }
}

static char inbuf[4096];
static size_t in_len;

static void read_stdin(void) {
  ssize_t n = read(0, inbuf + in_len, sizeof inbuf - 1 - in_len);
  if (n == 0) { stop_flag = 1; return; }            // the plant process is gone: so is the board
  if (n < 0) { if (errno != EAGAIN && errno != EINTR) stop_flag = 1; return; }
  in_len += (size_t)n;
  char *start = inbuf, *nl;
  while ((nl = memchr(start, '\n', in_len - (size_t)(start - inbuf)))) {
    *nl = 0;
    command(start);
    start = nl + 1;
  }
  in_len -= (size_t)(start - inbuf);
  memmove(inbuf, start, in_len);
  if (in_len == sizeof inbuf - 1) in_len = 0;       // a line that long is no command
}

static void no_sleep(avr_t *a, avr_cycle_count_t how_long) { (void)a; (void)how_long; }  // we pace

static void usage(void) {
  fprintf(stderr, "usage: twotank_boardsim --elf FW.elf [--link PATH] [--mcu NAME] [--freq-hz HZ] "
                  "[--avcc-mv MV] [--tick-us US] [--speed X]\n");
}

int main(int argc, char **argv) {
  const char *elf = NULL, *mcu = "atmega2560";
  unsigned long freq = 16000000, avcc = 5000, tick_us = 10000;
  double speed = 1.0;
  static const struct option opts[] = {
    {"elf", 1, 0, 'e'}, {"link", 1, 0, 'l'}, {"mcu", 1, 0, 'm'}, {"freq-hz", 1, 0, 'f'},
    {"avcc-mv", 1, 0, 'v'}, {"tick-us", 1, 0, 't'}, {"speed", 1, 0, 's'}, {0, 0, 0, 0}};
  for (int c; (c = getopt_long(argc, argv, "", opts, NULL)) != -1;) {
    switch (c) {
      case 'e': elf = optarg; break;
      case 'l': snprintf(link_path, sizeof link_path, "%s", optarg); break;
      case 'm': mcu = optarg; break;
      case 'f': freq = strtoul(optarg, NULL, 10); break;
      case 'v': avcc = strtoul(optarg, NULL, 10); break;
      case 't': tick_us = strtoul(optarg, NULL, 10); break;
      case 's': speed = strtod(optarg, NULL); break;
      default: usage(); return 1;
    }
  }
  if (!elf || freq < 1000000 || freq % 1000000 || avcc < 1000 || avcc > 6000 || tick_us < CHUNK_US ||
      !(speed >= 0.0)) {
    usage();
    fprintf(stderr, "twotank_boardsim: need --elf; --freq-hz a whole number of MHz; --avcc-mv 1000..6000; "
                    "--tick-us >= %d; --speed >= 0\n", CHUNK_US);
    return 1;
  }
  elf_firmware_t fw;
  memset(&fw, 0, sizeof fw);
  // libsimavr prints its loading messages on stdout, which is the pipe to the plant: to stderr
  fflush(stdout);
  int out = dup(1);
  dup2(2, 1);
  int loaded = elf_read_firmware(elf, &fw) != -1;
  if (loaded) {
    avr = avr_make_mcu_by_name(mcu);
    if (avr) {
      avr_init(avr);
      avr->log = LOG_WARNING;
      avr_load_firmware(avr, &fw);
    }
  }
  fflush(stdout);
  dup2(out, 1);
  close(out);
  if (!loaded) { fprintf(stderr, "twotank_boardsim: cannot load firmware %s\n", elf); return 1; }
  if (!avr) { fprintf(stderr, "twotank_boardsim: unknown MCU %s\n", mcu); return 1; }
  avr->frequency = (uint32_t)freq;                // the Mega's crystal, whatever the elf says
  avr->vcc = avr->avcc = avr->aref = (uint32_t)avcc;  // simavr's default AVCC is 3.3 V; the Mega's is 5 V
  avr->sleep = no_sleep;

  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), on_uart_out, NULL);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON), on_xon, NULL);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF), on_xoff, NULL);
  uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
  adc_in[0] = avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_ADC0);
  adc_in[1] = avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_ADC1);
  uart_flags();

  signal(SIGTERM, on_signal);
  signal(SIGINT, on_signal);
  signal(SIGPIPE, SIG_IGN);
  fcntl(0, F_SETFL, fcntl(0, F_GETFL) | O_NONBLOCK);
  setvbuf(stdout, NULL, _IOFBF, 1 << 16);
  if (pty_open() < 0) return 1;

  const avr_cycle_count_t chunk = (avr_cycle_count_t)(avr->frequency / 1000000) * CHUNK_US;
  const int64_t t0 = mono_ns(), c0 = cpu_ns();
  int64_t slip_ns = 0;           // wall time the board fell behind and did not make up
  uint64_t next_tick = 0;
  int last_duty = -1, last_outputs = -1, rc = 0;
  while (!stop_flag) {
    avr_cycle_count_t target = avr->cycle + chunk;
    while (avr->cycle < target) {
      int st = avr_run(avr);
      if (st == cpu_Done || st == cpu_Crashed) {
        fprintf(stderr, "twotank_boardsim: the MCU %s at pc 0x%x\n", st == cpu_Crashed ? "crashed" : "stopped",
                avr->pc);
        rc = 3;
        stop_flag = 1;
        break;
      }
    }
    uint64_t t = sim_us();
    int d = duty();
    if (d != last_duty) {
      printf("d %llu %d\n", (unsigned long long)t, d);
      last_duty = d;
    }
    int o = outputs();
    if (o != last_outputs) {
      printf("o %llu %d\n", (unsigned long long)t, o);
      last_outputs = o;
    }
    pump_io();
    int64_t wall = mono_ns() - t0;
    if (t >= next_tick) {
      printf("t %llu %d %lld %lld %lld\n", (unsigned long long)t, d, (long long)(wall / 1000),
             (long long)((cpu_ns() - c0) / 1000), (long long)(slip_ns / 1000));
      next_tick += tick_us;
    }
    fflush(stdout);
    // pace: wait (serving the pty and the plant) until the wall clock reaches the simulated time
    int64_t ahead = 0;
    if (speed > 0) {
      int64_t due = (int64_t)((double)t * 1000.0 / speed) + slip_ns;
      ahead = due - wall;
      if (ahead < -SLIP_LIMIT_NS) { slip_ns += -ahead; ahead = 0; }
    }
    for (;;) {
      struct pollfd fds[2] = {{0, POLLIN, 0}, {pty_master, POLLIN, 0}};
      struct timespec ts = {ahead > 0 ? ahead / 1000000000LL : 0, ahead > 0 ? ahead % 1000000000LL : 0};
      int n = ppoll(fds, pty_master >= 0 ? 2 : 1, &ts, NULL);
      if (n > 0 && (fds[0].revents & (POLLIN | POLLHUP))) read_stdin();
      if (n > 0 && pty_master >= 0 && (fds[1].revents & POLLIN)) pump_io();
      if (stop_flag || n <= 0) break;
      wall = mono_ns() - t0;
      ahead = speed > 0 ? (int64_t)((double)t * 1000.0 / speed) + slip_ns - wall : 0;
      if (ahead <= 0) break;
    }
  }
  int64_t wall = mono_ns() - t0;
  printf("end %llu %lld %lld %lld\n", (unsigned long long)sim_us(), (long long)(wall / 1000),
         (long long)((cpu_ns() - c0) / 1000), (long long)(slip_ns / 1000));
  fflush(stdout);
  pty_close();
  avr_terminate(avr);
  return rc;
}
