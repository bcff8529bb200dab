// STAND-IN (compile check only): arduino-esp32 2.0.x WiFi.h, the calls main.cpp uses.
#pragma once
#include <stddef.h>
#include <stdint.h>

#include <functional>

#include "Arduino.h"

typedef enum { WIFI_OFF = 0, WIFI_STA = 1 } wifi_mode_t;
typedef enum { WL_IDLE_STATUS = 0, WL_CONNECTED = 3, WL_DISCONNECTED = 6 } wl_status_t;
typedef enum {
  ARDUINO_EVENT_WIFI_STA_GOT_IP = 7,
  ARDUINO_EVENT_WIFI_STA_DISCONNECTED = 5,
} arduino_event_id_t;
typedef arduino_event_id_t WiFiEvent_t;
typedef struct { int dummy; } arduino_event_info_t;
typedef arduino_event_info_t WiFiEventInfo_t;
typedef std::function<void(arduino_event_id_t event, arduino_event_info_t info)> WiFiEventFuncCb;

class WiFiClass {
 public:
  bool mode(wifi_mode_t m);
  bool setSleep(bool enabled);
  wl_status_t begin(const char* ssid, const char* passphrase = nullptr);
  bool reconnect();
  wl_status_t status();
  int8_t RSSI();
  bool setAutoReconnect(bool autoReconnect);
  int onEvent(WiFiEventFuncCb cbEvent, arduino_event_id_t event);
};
extern WiFiClass WiFi;

class WiFiClient {
 public:
  int connect(const char* host, uint16_t port, int32_t timeout_ms);
  int setNoDelay(bool nodelay);
  size_t write(const uint8_t* buf, size_t size);
  int available();
  int read(uint8_t* buf, size_t size);
  uint8_t connected();
  void stop();
};
