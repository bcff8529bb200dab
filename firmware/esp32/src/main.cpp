// ESP32 glue for the x2node core (lib/x2node): an X2 on UART2 (UART1 on the C3), Wi-Fi
// to the gateway.
//
// NOT RUN ON HARDWARE (see ../README.md): compile-checked on the host against stand-ins of
// the arduino-esp32 2.0.x / ESP-IDF 4.4 calls it uses (test/standins/), so the glue and the
// core's interfaces stay in step; the core itself is tested on the host and on rv32imc.
//
// Shape (research note x2-protocol.md, section 4):
// * UART2 at 115200 8N1, RX only, with a 16 KiB driver buffer set BEFORE begin() (pitfall 1)
//   and an error callback that drains the buffer after an overflow (pitfall 2); a watchdog
//   re-initialises the UART when no valid packet came for 2 s.
// * A high-priority task drains the UART and stamps each read with esp_timer_get_time()
//   (the clock-stamp rule of docs/protocol.md); it never waits for the network: while the
//   gateway is away the ring drops its oldest frames.
// * Wi-Fi power save off (pitfall 4), reconnect driven by Wi-Fi events (pitfall 9), the
//   gateway link by the core's Link (back-off with jitter, 5 min after a refusal).
// * A minimal WebSocket client on WiFiClient with TCP_NODELAY (pitfall 6).
// * LEDC PWM on M_CTR, duty from the core's motor PID on the revolution period.
// * Configuration in NVS, set over the USB serial console: "set KEY VALUE", "show", "reboot".
// * The task watchdog on both tasks.
#include <Arduino.h>
#include <Preferences.h>
#include <WiFi.h>
#include <esp_task_wdt.h>
#include <esp_wifi.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "freertos/semphr.h"
#include "freertos/task.h"
#include "x2node/link.h"
#include "x2node/motor.h"
#include "x2node/uplink.h"

namespace {

#if defined(CONFIG_IDF_TARGET_ESP32C3)
// The C3 has UART0 (USB console) and UART1 only: UART1 with its RX remapped.
constexpr int kLidarUart = 1;
constexpr int kLidarRxPin = 5;  // X2 Tx -> GPIO5
constexpr int kMotorPin = 4;    // M_CTR
#else
constexpr int kLidarUart = 2;
constexpr int kLidarRxPin = 16;  // X2 Tx -> GPIO16 (UART2 RX); on WROVER use GPIO32 (PSRAM)
constexpr int kMotorPin = 25;    // M_CTR
#endif
constexpr uint8_t kMotorChannel = 0;
constexpr uint32_t kMotorPwmHz = 10000;
constexpr uint8_t kMotorPwmBits = 10;  // 0..1023 ~ per mille
constexpr size_t kUartBufferBytes = 16384;  // ~2.4 s of X2 data
constexpr size_t kReadBytes = 1024;
constexpr size_t kRingBytes = 86016;  // 84 KiB: > 10 s of outage; all buffers < 100 kB
constexpr uint32_t kWatchdogS = 10;
const char* const kFirmwareVersion = "x2node-esp32 0.1.0";

struct Config {
  char ssid[33];
  char pass[65];
  char host[64];
  uint32_t port;
  char node[33];
  char token[96];
  uint32_t heading_decideg;  // the node's mounting heading, reported by the gateway config
  uint32_t target_centihz;
  uint32_t more_duty_faster;
};

Config g_cfg;
Preferences g_prefs;
HardwareSerial g_lidar(kLidarUart);
WiFiClient g_sock;
SemaphoreHandle_t g_lock;  // one owner of the core and the socket at a time

x2node::UplinkStorage<kRingBytes, x2node::protocol::kDefaultMaxFrameBytes> g_storage;
x2node::UplinkConfig make_uplink_config() {
  x2node::UplinkConfig c;
  c.ring_bytes = kRingBytes;
  return c;
}
x2node::Uplink* g_up;
x2node::Link* g_link;
x2node::MotorPid* g_motor;

volatile uint32_t g_uart_errors = 0;  // set by the UART event task, taken by the reader
volatile uint32_t g_uart_overruns = 0;
volatile bool g_wifi_up = false;

// --------------------------------------------------------------------- WebSocket client

uint32_t g_mask = 0;
bool g_ws_open = false;
uint8_t g_rx[4096];
size_t g_rx_len = 0;

bool ws_write(uint8_t opcode, const uint8_t* data, size_t len) {
  uint8_t head[8];
  size_t at = 0;
  head[at++] = static_cast<uint8_t>(0x80 | opcode);
  if (len < 126) {
    head[at++] = static_cast<uint8_t>(0x80 | len);
  } else {
    head[at++] = 0x80 | 126;
    head[at++] = static_cast<uint8_t>(len >> 8);
    head[at++] = static_cast<uint8_t>(len);
  }
  g_mask = esp_random();
  uint8_t mask[4];
  memcpy(mask, &g_mask, 4);
  memcpy(head + at, mask, 4);
  at += 4;
  if (g_sock.write(head, at) != at) return false;
  // Masked in place in small blocks: no second copy of the frame.
  uint8_t block[256];
  for (size_t i = 0; i < len; i += sizeof block) {
    const size_t n = len - i < sizeof block ? len - i : sizeof block;
    for (size_t k = 0; k < n; ++k) block[k] = data[i + k] ^ mask[(i + k) & 3];
    if (g_sock.write(block, n) != n) return false;
  }
  return true;
}

struct SocketSink final : x2node::MessageSink {
  bool broken = false;
  void send(const uint8_t* d, size_t n) override {
    if (!g_ws_open || broken) return;  // DATA stays in the ring; resent after WELCOME
    if (!ws_write(0x2, d, n)) broken = true;
  }
};
SocketSink g_sink;

struct MotorTap final : x2node::RingStartListener {
  void on_ring_start(uint64_t stamp_us) override {
    if (g_motor->on_ring_start(stamp_us)) {
      ledcWrite(kMotorChannel, g_motor->duty_permille() * ((1u << kMotorPwmBits) - 1) / 1000u);
    }
  }
};
MotorTap g_tap;

// Opens the socket and upgrades; 0 on success, else the HTTP status (or -1).
int ws_open() {
  if (!g_sock.connect(g_cfg.host, static_cast<uint16_t>(g_cfg.port), 5000)) return -1;
  g_sock.setNoDelay(true);
  char req[512];
  const int n = snprintf(req, sizeof req,
                         "GET /api/v1/nodes/%s/stream HTTP/1.1\r\nHost: %s:%u\r\n"
                         "Upgrade: websocket\r\nConnection: Upgrade\r\n"
                         "Sec-WebSocket-Key: eDJub2RlLWVzcDMyLWtleQ==\r\n"
                         "Sec-WebSocket-Version: 13\r\nAuthorization: Bearer %s\r\n\r\n",
                         g_cfg.node, g_cfg.host, static_cast<unsigned>(g_cfg.port), g_cfg.token);
  if (n <= 0 || static_cast<size_t>(n) >= sizeof req) return -1;
  g_sock.write(reinterpret_cast<const uint8_t*>(req), static_cast<size_t>(n));
  g_rx_len = 0;
  const unsigned long t0 = millis();
  while (millis() - t0 < 5000) {
    const int got = g_sock.read(g_rx + g_rx_len, sizeof g_rx - 1 - g_rx_len);
    if (got > 0) {
      g_rx_len += static_cast<size_t>(got);
      g_rx[g_rx_len] = 0;
      char* end = strstr(reinterpret_cast<char*>(g_rx), "\r\n\r\n");
      if (end) {
        int status = 0;
        sscanf(reinterpret_cast<char*>(g_rx), "HTTP/1.%*d %d", &status);
        const size_t head = static_cast<size_t>(end + 4 - reinterpret_cast<char*>(g_rx));
        memmove(g_rx, g_rx + head, g_rx_len - head);
        g_rx_len -= head;
        return status == 101 ? 0 : status;
      }
    } else if (!g_sock.connected()) {
      break;
    } else {
      vTaskDelay(pdMS_TO_TICKS(5));
    }
  }
  g_sock.stop();
  return -1;
}

// Reads and handles what the gateway sent; false when the connection ended (code set).
bool ws_poll(uint16_t& code) {
  while (g_sock.available() > 0 && g_rx_len < sizeof g_rx) {
    const int got = g_sock.read(g_rx + g_rx_len, sizeof g_rx - g_rx_len);
    if (got <= 0) break;
    g_rx_len += static_cast<size_t>(got);
  }
  for (;;) {
    if (g_rx_len < 2) break;
    const uint8_t op = g_rx[0] & 0x0F;
    size_t n = g_rx[1] & 0x7F;
    size_t at = 2;
    if (n == 126) {
      if (g_rx_len < 4) break;
      n = (static_cast<size_t>(g_rx[2]) << 8) | g_rx[3];
      at = 4;
    } else if (n == 127 || n > sizeof g_rx - 4) {
      code = 1009;
      return false;
    }
    if (g_rx_len < at + n) break;
    const uint8_t* payload = g_rx + at;
    if (op == 0x2) {
      g_link->message(payload, n, static_cast<uint64_t>(esp_timer_get_time()), g_sink);
    } else if (op == 0x8) {
      code = n >= 2 ? static_cast<uint16_t>((payload[0] << 8) | payload[1]) : 1005;
      return false;
    } else if (op == 0x9) {
      ws_write(0xA, payload, n);
    }
    memmove(g_rx, g_rx + at + n, g_rx_len - at - n);
    g_rx_len -= at + n;
  }
  if (!g_sock.connected() || g_sink.broken) {
    code = 1006;
    return false;
  }
  return true;
}

// --------------------------------------------------------------------- UART

void on_uart_error(hardwareSerial_error_t e) {
  g_uart_errors = g_uart_errors + 1;
  if (e == UART_BUFFER_FULL_ERROR || e == UART_FIFO_OVF_ERROR) {
    g_uart_overruns = g_uart_overruns + 1;
  }
}

void uart_begin() {
  g_lidar.setRxBufferSize(kUartBufferBytes);  // before begin(): ignored after it
  g_lidar.begin(115200, SERIAL_8N1, kLidarRxPin, -1);
  g_lidar.onReceiveError(on_uart_error);
}

void uart_task(void*) {
  esp_task_wdt_add(nullptr);
  static uint8_t buf[kReadBytes];
  uint32_t packets_seen = 0;
  int64_t last_packet_us = esp_timer_get_time();
  for (;;) {
    esp_task_wdt_reset();
    const int avail = g_lidar.available();
    if (avail <= 0) {
      vTaskDelay(pdMS_TO_TICKS(2));
    } else {
      const size_t n = g_lidar.read(buf, static_cast<size_t>(avail) < sizeof buf ? avail : sizeof buf);
      const int64_t t = esp_timer_get_time();  // stamp on the read, not when framing
      xSemaphoreTake(g_lock, portMAX_DELAY);
      const uint32_t errors = g_uart_errors, overruns = g_uart_overruns;
      g_uart_errors = 0;
      g_uart_overruns = 0;
      if (errors) g_up->note_uart_errors(errors, overruns);
      g_up->feed_received(buf, n, static_cast<uint64_t>(t), g_sink);
      xSemaphoreGive(g_lock);
    }
    const int64_t now = esp_timer_get_time();
    if (g_up->framer().packets != packets_seen) {
      packets_seen = g_up->framer().packets;
      last_packet_us = now;
    } else if (now - last_packet_us > 2000000) {
      // RX lock-up after an overflow (arduino-esp32#6336): start the UART again.
      g_lidar.end();
      uart_begin();
      last_packet_us = now;
    }
  }
}

// --------------------------------------------------------------------- config console

void load_config() {
  g_prefs.begin("x2node", false);
  g_prefs.getString("ssid", g_cfg.ssid, sizeof g_cfg.ssid);
  g_prefs.getString("pass", g_cfg.pass, sizeof g_cfg.pass);
  g_prefs.getString("host", g_cfg.host, sizeof g_cfg.host);
  g_prefs.getString("node", g_cfg.node, sizeof g_cfg.node);
  g_prefs.getString("token", g_cfg.token, sizeof g_cfg.token);
  g_cfg.port = g_prefs.getUInt("port", 8000);
  g_cfg.heading_decideg = g_prefs.getUInt("heading", 0);
  g_cfg.target_centihz = g_prefs.getUInt("hz100", 600);
  g_cfg.more_duty_faster = g_prefs.getUInt("polarity", 1);
}

void console() {
  static char line[160];
  static size_t len = 0;
  while (Serial.available() > 0) {
    const int c = Serial.read();
    if (c != '\n' && c != '\r') {
      if (len + 1 < sizeof line) line[len++] = static_cast<char>(c);
      continue;
    }
    line[len] = 0;
    len = 0;
    char key[16] = {0};
    char value[128] = {0};
    if (sscanf(line, "set %15s %127s", key, value) == 2) {
      const bool number = !strcmp(key, "port") || !strcmp(key, "heading") ||
                          !strcmp(key, "hz100") || !strcmp(key, "polarity");
      if (number) {
        g_prefs.putUInt(key, static_cast<uint32_t>(strtoul(value, nullptr, 10)));
      } else {
        g_prefs.putString(key, value);
      }
      Serial.printf("ok: %s set (reboot to apply)\n", key);
    } else if (!strcmp(line, "show")) {
      Serial.printf("ssid=%s host=%s port=%u node=%s token=%s heading=%u hz100=%u polarity=%u\n",
                    g_cfg.ssid, g_cfg.host, static_cast<unsigned>(g_cfg.port), g_cfg.node,
                    g_cfg.token[0] ? "(set)" : "(none)", static_cast<unsigned>(g_cfg.heading_decideg),
                    static_cast<unsigned>(g_cfg.target_centihz),
                    static_cast<unsigned>(g_cfg.more_duty_faster));
    } else if (!strcmp(line, "reboot")) {
      esp_restart();
    } else if (line[0]) {
      Serial.printf("commands: set ssid|pass|host|port|node|token|heading|hz100|polarity VALUE; "
                    "show; reboot\n");
    }
  }
}

void on_wifi_event(arduino_event_id_t event, arduino_event_info_t) {
  if (event == ARDUINO_EVENT_WIFI_STA_GOT_IP) g_wifi_up = true;
  if (event == ARDUINO_EVENT_WIFI_STA_DISCONNECTED) {
    g_wifi_up = false;
    WiFi.reconnect();  // event-driven: no polling of WiFi.status() needed
  }
}

}  // namespace

// --------------------------------------------------------------------- Arduino entry points

void setup() {
  Serial.begin(115200);
  load_config();
  esp_task_wdt_init(kWatchdogS, true);
  esp_task_wdt_add(nullptr);
  g_lock = xSemaphoreCreateMutex();
  static x2node::Uplink up(esp_random() | 1u, make_uplink_config(), g_storage.buffers());
  static x2node::Link link(up, esp_random());
  x2node::MotorConfig mc;
  mc.target_centihz = g_cfg.target_centihz;
  mc.more_duty_is_faster = g_cfg.more_duty_faster != 0;
  static x2node::MotorPid motor(mc);
  g_up = &up;
  g_link = &link;
  g_motor = &motor;
  up.set_ring_start_listener(&g_tap);

  ledcSetup(kMotorChannel, kMotorPwmHz, kMotorPwmBits);
  ledcAttachPin(kMotorPin, kMotorChannel);
  ledcWrite(kMotorChannel, motor.duty_permille() * ((1u << kMotorPwmBits) - 1) / 1000u);
  uart_begin();

  WiFi.mode(WIFI_STA);
  WiFi.setSleep(false);        // modem sleep adds 100-1500 ms latency spikes
  esp_wifi_set_ps(WIFI_PS_NONE);
  WiFi.setAutoReconnect(true);
  WiFi.onEvent(on_wifi_event, ARDUINO_EVENT_WIFI_STA_GOT_IP);
  WiFi.onEvent(on_wifi_event, ARDUINO_EVENT_WIFI_STA_DISCONNECTED);
  if (g_cfg.ssid[0]) WiFi.begin(g_cfg.ssid, g_cfg.pass);
#if defined(CONFIG_IDF_TARGET_ESP32C3)
  const BaseType_t core = 0;  // single core
#else
  const BaseType_t core = 1;  // the Wi-Fi stack runs on core 0
#endif
  xTaskCreatePinnedToCore(uart_task, "x2-uart", 4096, nullptr, 20, nullptr, core);
  Serial.printf("%s: node %s, gateway %s:%u\n", kFirmwareVersion, g_cfg.node, g_cfg.host,
                static_cast<unsigned>(g_cfg.port));
}

void loop() {
  esp_task_wdt_reset();
  console();
  const uint64_t now = static_cast<uint64_t>(esp_timer_get_time());
  x2node::Status platform{};
  platform.uptime_s = static_cast<uint32_t>(now / 1000000u);
  platform.free_heap_bytes = ESP.getFreeHeap();
  platform.min_free_heap_bytes = ESP.getMinFreeHeap();
  platform.rssi_dbm = g_wifi_up ? WiFi.RSSI() : x2node::protocol::kRssiUnknown;
  platform.reset_reason = static_cast<uint8_t>(esp_reset_reason());
  platform.firmware_version = kFirmwareVersion;
  xSemaphoreTake(g_lock, portMAX_DELAY);
  platform.scan_freq_centihz = g_motor->scan_freq_centihz();
  platform.motor_duty_permille = g_motor->duty_permille();
  x2node::Link::Action action = x2node::Link::Action::kNone;
  if (g_wifi_up || g_link->connected()) {
    action = g_link->tick(now, g_sink, platform);
  } else {
    g_up->poll(now, g_sink);  // offline: frames still close on time and go into the ring
  }
  if (action == x2node::Link::Action::kConnect) {
    xSemaphoreGive(g_lock);  // connecting blocks: the UART task keeps framing meanwhile
    const int r = ws_open();
    xSemaphoreTake(g_lock, portMAX_DELAY);
    const uint64_t t = static_cast<uint64_t>(esp_timer_get_time());
    if (r == 0) {
      g_ws_open = true;
      g_sink.broken = false;
      g_link->opened(t, g_sink);
    } else {
      g_link->ended(r > 0 ? x2node::LinkEnd::kHttpStatus : x2node::LinkEnd::kConnectFailed,
                    static_cast<uint16_t>(r > 0 ? r : 0), t);
    }
  } else if (action == x2node::Link::Action::kDrop) {
    g_sock.stop();
    g_ws_open = false;
    g_link->ended(x2node::LinkEnd::kDropped, 0, now);
  } else if (g_ws_open) {
    uint16_t code = 0;
    if (!ws_poll(code)) {
      g_sock.stop();
      g_ws_open = false;
      g_link->ended(x2node::LinkEnd::kClosed, code, now);
    }
  }
  xSemaphoreGive(g_lock);
  vTaskDelay(pdMS_TO_TICKS(2));
}
