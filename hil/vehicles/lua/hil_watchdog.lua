-- hil_watchdog.lua: a vehicle-side watchdog for the parafoil-hil servo bridge (ArduPilot Lua).
--
-- When the bridge's HEARTBEAT stops for TIMEOUT_MS, it holds every controlled output at its
-- SERVOn_TRIM, refreshed every PERIOD_MS, until the bridge is heard again. It is what makes
-- command = "do_set_servo" safe after kill -9 of the bridge: ArduPilot holds a DO_SET_SERVO
-- pulse for ever otherwise. (command = "rc_override" needs no script: ArduPilot returns to the
-- pilot's RC input RC_OVERRIDE_TIME after the last override.)
--
-- Install: copy to the flight controller's APM/scripts/, set SCR_ENABLE = 1, reboot. Edit
-- CHANNELS to the vehicle file's servo numbers.
--
-- Limits, honestly:
-- * It has NOT been run on a real flight controller or in SITL. Its logic is unit-tested with a
--   Lua 5.4 interpreter against stand-ins of the ArduPilot bindings it uses (tests/test_mavlink.py);
--   the bindings themselves (gcs:last_seen, SRV_Channels:set_output_pwm_chan_timeout, param:get,
--   millis) are as ArduPilot's scripting documentation describes them.
-- * gcs:last_seen() is the last HEARTBEAT from the ground station whose system id is SYSID_MYGCS
--   (255 by default, the bridge's). A ground station with the same id keeps it alive: give the
--   pilot's ground station another id, or the watchdog cannot tell the bridge is gone.

local CHANNELS = {9, 10, 11}  -- SERVOn outputs the bridge drives (1-based, as SERVOn_*)
local TIMEOUT_MS = 1000       -- the bridge sends HEARTBEAT at 5 Hz
local PERIOD_MS = 50
local MAV_SEVERITY_WARNING = 4

local heard = false           -- the bridge was heard at least once since boot
local holding = false

local function ms(v)  -- ArduPilot's uint32_t (or a plain number) as a Lua number
  if type(v) == "number" then
    return v
  end
  return v:toint()
end

local function trims()
  for _, n in ipairs(CHANNELS) do
    local trim = param:get(string.format("SERVO%d_TRIM", n))
    if trim then
      SRV_Channels:set_output_pwm_chan_timeout(n - 1, math.floor(trim), 3 * PERIOD_MS)
    end
  end
end

function update()
  local seen = ms(gcs:last_seen())  -- 0: never seen since boot
  local age = nil
  if seen ~= 0 then
    age = ms(millis()) - seen
  end
  if age ~= nil and age <= TIMEOUT_MS then
    heard = true
    if holding then
      holding = false
      gcs:send_text(MAV_SEVERITY_WARNING, "hil watchdog: bridge back, servos released")
    end
  elseif heard then
    trims()
    if not holding then
      holding = true
      gcs:send_text(MAV_SEVERITY_WARNING, "hil watchdog: bridge silent, servos to trim")
    end
  end
  return update, PERIOD_MS
end

return update, PERIOD_MS
