// twotank_rig.ino -- Arduino Mega 2560 firmware of the two-tank rig.
// Protocol: ../PROTOCOL.md (v2), the same document as agents/rig/emulator.py and protocol.py.
//
// Streams "$S,seq,adc1,adc2,pump_mv,cmd_seq,rx_bad,status,outputs*CRC\n" every period, takes pump
// commands "$P,seq,mv*CRC\n" and output commands "$O,seq,bits*CRC\n", and puts the pump and the
// outputs in their safe state (pump off, valve open, inflow off) when no valid pump command came
// for watchdog_ms.
// Wiring: tank-1 sensor amplifier -> A0, tank-2 -> A1 (0..5 V); motor driver (L298N-style) enable
// on pin 9 (PWM, with a pull-down so the pump is off while the board resets), IN1 = 8, IN2 = 7.
// Digital outputs (v2), each through a driver (MOSFET or relay) with a pull-down on its input, so
// that a board in reset (pins high-impedance) or unpowered leaves them safe: pin 22 energises the
// normally-open solenoid valve on tank 1's outlet (HIGH = closed), pin 23 runs the auxiliary pump
// (or opens the valve) of the inflow into tank 2 (HIGH = on).
// Only Arduino core and avr-libc APIs.

#include <Arduino.h>
#include <avr/wdt.h>

static const uint8_t PIN_H1 = A0;
static const uint8_t PIN_H2 = A1;
static const uint8_t PIN_PWM = 9;
static const uint8_t PIN_IN1 = 8;
static const uint8_t PIN_IN2 = 7;
static const uint8_t PIN_VALVE1 = 22;   // PA0: tank 1's outlet valve, HIGH = closed (output bit 0)
static const uint8_t PIN_INFLOW2 = 23;  // PA1: the auxiliary inflow into tank 2, HIGH = on (bit 1)

static const uint32_t PROTO = 2;
static const uint32_t FW_VERSION = 10100;   // 1.1.0 as major*10000 + minor*100 + patch
static const uint32_t OUT_VALVE1 = 1, OUT_INFLOW2 = 2;
static const uint32_t OUTPUTS = OUT_VALVE1 | OUT_INFLOW2;  // the outputs this board drives
static const uint32_t ADC_MAX = 1023;
static const uint32_t VREF_MV = 5000;
static const uint32_t PUMP_MAX_MV = 12000;  // pump supply: 100 % duty
static const uint8_t MAX_FRAME = 80;

// status bits (PROTOCOL.md)
static const uint8_t ST_WATCHDOG = 1, ST_PUMP_ON = 2, ST_ADC1_RAIL = 4, ST_ADC2_RAIL = 8,
                     ST_RX_ERROR = 16, ST_LATE = 32;

static uint32_t periodMs = 100;
static uint32_t watchdogMs = 500;
static uint32_t seq = 0;            // seq of the next sample
static uint32_t cmdExpected = 0;    // next in-sequence host seq
static bool cmdAnchored = false;    // false until the first valid host frame
static uint32_t cmdSeq = 0;         // seq of the last accepted host frame
static uint32_t rxBad = 0;
static bool rxError = false;
static uint32_t pumpMv = 0;
static uint32_t outputs = 0;        // digital output bits in force (0: all safe)
static bool tripped = true;         // pump held off until the first valid P
static uint32_t lastCmdMs = 0;
static uint32_t nextMs = 0;

static char rx[MAX_FRAME + 1];
static uint8_t rxLen = 0;
static bool inFrame = false;
static char tx[96];
static uint8_t txLen = 0;

static uint16_t crc16(const char *s, uint8_t n) {  // CRC-16/CCITT-FALSE
  uint16_t c = 0xFFFF;
  for (uint8_t i = 0; i < n; i++) {
    c ^= (uint16_t)(uint8_t)s[i] << 8;
    for (uint8_t b = 0; b < 8; b++) c = (c & 0x8000) ? (uint16_t)((c << 1) ^ 0x1021) : (uint16_t)(c << 1);
  }
  return c;
}

static void txBegin(char type) { txLen = 0; tx[txLen++] = type; }

static void txField(uint32_t v) {
  tx[txLen++] = ',';
  ultoa(v, tx + txLen, 10);
  txLen += strlen(tx + txLen);
}

static void txSend() {
  static const char HEX_DIGITS[] = "0123456789ABCDEF";
  uint16_t c = crc16(tx, txLen);
  Serial.write('$');
  Serial.write((const uint8_t *)tx, txLen);
  Serial.write('*');
  for (int8_t sh = 12; sh >= 0; sh -= 4) Serial.write(HEX_DIGITS[(c >> sh) & 0xF]);
  Serial.write('\n');
}

static void applyPump() {            // duty to the nearest of the 255 steps (truncating lost up to 47 mV)
  analogWrite(PIN_PWM, (int)((pumpMv * 255UL + PUMP_MAX_MV / 2) / PUMP_MAX_MV));
}

static void applyOutputs() {
  digitalWrite(PIN_VALVE1, (outputs & OUT_VALVE1) ? HIGH : LOW);
  digitalWrite(PIN_INFLOW2, (outputs & OUT_INFLOW2) ? HIGH : LOW);
}

static void stopPump() {             // the safe state: pump off, valve open, inflow off
  pumpMv = 0;
  tripped = true;
  applyPump();
  outputs = 0;
  applyOutputs();
}

static void sendHello() {
  txBegin('H');
  txField(seq); txField(PROTO); txField(FW_VERSION); txField(periodMs); txField(watchdogMs);
  txField(ADC_MAX); txField(VREF_MV); txField(PUMP_MAX_MV); txField(OUTPUTS);
  txSend();
}

static uint16_t readAdc(uint8_t pin) {
  analogRead(pin);                    // discard: the sample-and-hold settles after a mux switch
  uint16_t sum = 0;
  for (uint8_t i = 0; i < 4; i++) sum += analogRead(pin);
  return sum / 4;                     // still 0..1023: the host's adc_max stays 1023
}

static void sendSample(bool late) {
  uint16_t a1 = readAdc(PIN_H1);
  uint16_t a2 = readAdc(PIN_H2);
  uint8_t st = 0;
  if (tripped) st |= ST_WATCHDOG;
  if (pumpMv > 0) st |= ST_PUMP_ON;
  if (a1 == 0 || a1 == ADC_MAX) st |= ST_ADC1_RAIL;
  if (a2 == 0 || a2 == ADC_MAX) st |= ST_ADC2_RAIL;
  if (rxError) st |= ST_RX_ERROR;
  if (late) st |= ST_LATE;
  rxError = false;
  txBegin('S');
  txField(seq); txField(a1); txField(a2); txField(pumpMv); txField(cmdSeq); txField(rxBad); txField(st);
  txField(outputs);
  txSend();
  seq++;
}

static void reject() {
  rxBad++;
  rxError = true;
}

static int8_t hexValue(char ch) {
  if (ch >= '0' && ch <= '9') return ch - '0';
  if (ch >= 'A' && ch <= 'F') return ch - 'A' + 10;
  return -1;
}

// rx holds one frame between '$' and '\n': "T,seq[,value]*CRC" (maybe with a trailing '\r').
static void handleLine() {
  uint8_t n = rxLen;
  if (n > 0 && rx[n - 1] == '\r') n--;
  if (n < 7 || rx[n - 5] != '*') { reject(); return; }
  uint16_t crc = 0;
  for (uint8_t i = n - 4; i < n; i++) {
    int8_t d = hexValue(rx[i]);
    if (d < 0) { reject(); return; }
    crc = (uint16_t)((crc << 4) | (uint8_t)d);
  }
  uint8_t bodyLen = n - 5;
  if (crc16(rx, bodyLen) != crc) { reject(); return; }

  char type = rx[0];
  uint32_t f[2] = {0, 0};
  uint8_t nf = 0;
  uint8_t i = 1;
  while (i < bodyLen) {
    if (rx[i] != ',' || nf >= 2) { reject(); return; }
    i++;
    uint32_t v = 0;
    uint8_t digits = 0;
    while (i < bodyLen && rx[i] >= '0' && rx[i] <= '9') {
      uint8_t d = rx[i] - '0';
      if (digits == 10) { reject(); return; }  // PROTOCOL.md: at most 10 digits (leading zeros too)
      if (v > 429496729UL || (v == 429496729UL && d > 5)) { reject(); return; }  // > 2^32 - 1
      v = v * 10 + d;
      digits++;
      i++;
    }
    if (digits == 0) { reject(); return; }
    f[nf++] = v;
  }
  uint8_t need = (type == 'V') ? 1 : 2;
  if ((type != 'P' && type != 'W' && type != 'T' && type != 'V' && type != 'O') || nf != need) { reject(); return; }

  uint32_t s = f[0];
  if (type == 'V') {                  // a new host session: re-anchor, pump off, say who we are
    cmdExpected = s + 1;
    cmdAnchored = true;
    cmdSeq = s;
    stopPump();
    sendHello();
    return;
  }
  if (cmdAnchored && (int32_t)(s - cmdExpected) < 0) { reject(); return; }  // duplicate or late
  if (type == 'W') {
    if (f[1] < 20 || f[1] > 60000) { reject(); return; }
    watchdogMs = f[1];
  } else if (type == 'T') {
    if (f[1] < 5 || f[1] > 1000) { reject(); return; }
    periodMs = f[1];
  } else if (type == 'O') {           // held only while pump commands keep the watchdog fed
    if (f[1] & ~OUTPUTS) { reject(); return; }
    outputs = f[1];
    applyOutputs();
  } else {
    pumpMv = f[1] > PUMP_MAX_MV ? PUMP_MAX_MV : f[1];
    tripped = false;
    lastCmdMs = millis();
    applyPump();
  }
  cmdExpected = s + 1;
  cmdAnchored = true;
  cmdSeq = s;
}

static void pollSerial() {
  while (Serial.available() > 0) {
    char ch = (char)Serial.read();
    if (ch == '$') {                  // a frame starts; one still open was cut short
      if (inFrame) reject();
      inFrame = true;
      rxLen = 0;
    } else if (!inFrame) {
      // garbage between frames: ignored
    } else if (ch == '\n') {
      inFrame = false;
      handleLine();
    } else if (rxLen >= MAX_FRAME - 2) {  // with its "$" and "\n" the frame would exceed MAX_FRAME
      inFrame = false;
      reject();
    } else {
      rx[rxLen++] = ch;
    }
  }
}

void setup() {
  MCUSR = 0;
  wdt_disable();
  pinMode(PIN_PWM, OUTPUT);
  pinMode(PIN_IN1, OUTPUT);
  pinMode(PIN_IN2, OUTPUT);
  pinMode(PIN_VALVE1, OUTPUT);
  pinMode(PIN_INFLOW2, OUTPUT);
  digitalWrite(PIN_IN1, HIGH);        // one direction only: the pump fills tank 2
  digitalWrite(PIN_IN2, LOW);
  stopPump();
  Serial.begin(115200);
  sendHello();
  nextMs = millis() + periodMs;
  wdt_enable(WDTO_250MS);             // a hung firmware resets the MCU, and the reset stops the pump
}

void loop() {
  wdt_reset();
  pollSerial();
  uint32_t now = millis();
  // no valid P for watchdog_ms: pump off and outputs safe (also outputs set by an O while tripped)
  if ((!tripped || outputs) && now - lastCmdMs > watchdogMs) stopPump();
  if ((int32_t)(now - nextMs) >= 0) {
    bool late = now - nextMs >= periodMs;
    if (late) nextMs = now;           // missed ticks are skipped, not sent in a burst
    nextMs += periodMs;
    sendSample(late);
  }
}
