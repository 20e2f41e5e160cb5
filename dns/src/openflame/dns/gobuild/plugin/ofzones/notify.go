package ofzones

// notify sends NOTIFY (through the transfer plugin, to its "to" addresses) for each zone whose
// serial changed.
func (z *OfZones) notify(origins []string) {
	if z.xfer == nil {
		return
	}
	for _, origin := range origins {
		if err := z.xfer.Notify(origin); err != nil {
			oflog.Warningf("notify for %s: %s", origin, err)
		}
	}
}
